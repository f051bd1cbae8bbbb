"""The package's floors follow one rollout's journey; no import of ``rlwg`` points up the journey.

Every module under ``rlwg/`` is parsed (no import is executed), and every import of an ``rlwg``
module is checked against :data:`FLOORS`: imports at module level, inside functions (the lazy ones),
under ``TYPE_CHECKING``, relative ones, and the module names that a module hands to
``importlib.import_module`` as string constants (the lazy tables of ``__init__`` files).
"""

from __future__ import annotations

import ast
import functools
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "rlwg"

# The one table of the floors, lowest first: a module may import its own floor and the floors below.
# The key is the first name under ``rlwg`` (a sub-package or a top-level module); ``""`` is ``rlwg``
# itself. A new top-level name must be given its floor here (the test says so).
FLOORS: dict[str, int] = {
    "": 1,
    "_C": 1,
    "geometry": 1,
    "ops": 1,
    "files": 1,
    "text_tables": 1,
    "seeds": 1,
    "usage": 1,
    "options": 1,
    "data": 2,
    "models": 2,
    "diffusion": 2,
    "evaluators": 3,
    "metrics": 4,
    "rewards": 5,
    "training": 6,
    "evaluation": 6,
    # the programs (``python -m rlwg.<name>``): each module directly in rlwg/ that has a ``main``
    "fit": 7,
    "evaluate": 7,
    "convert": 7,
    "evaluator_report": 7,
    "sft_psnr": 7,
    "synthetic_clips": 7,
}
# Stages that share a floor without depending on each other: neither may import the other (training
# and evaluation are two users of the stages below; what both need lives below them).
SIBLINGS = frozenset({"training", "evaluation"})

# Leaks owned by another part of the consolidation, allowed here until it lands: (the importing file,
# or a folder of them ending in "/", and the first name under rlwg it imports). The layering test
# fails on any leak not listed, and test_known_leaks_still_exist fails on an entry that no longer
# matches a leak, so the list empties as the fixes land (empty: every import points down the journey).
KNOWN: set[tuple[str, str]] = set()


@dataclass(frozen=True)
class Import:
    file: str  # relative to the repository root, e.g. "rlwg/data/loader.py"
    line: int
    target: str  # the imported module, e.g. "rlwg.evaluation.regimes"


def module_name(file: str) -> str:
    """``"rlwg/data/loader.py"`` -> ``"rlwg.data.loader"``; ``"rlwg/data/__init__.py"`` -> ``"rlwg.data"``."""
    parts = list(Path(file).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def top_name(module: str) -> str:
    """``"rlwg.data.loader"`` -> ``"data"``; ``"rlwg"`` -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _calls_import_module(tree: ast.AST) -> bool:
    return any(
        isinstance(n, ast.Call)
        and (
            (isinstance(n.func, ast.Attribute) and n.func.attr == "import_module")
            or (isinstance(n.func, ast.Name) and n.func.id == "import_module")
        )
        for n in ast.walk(tree)
    )


def imports_of(path: Path, modules: set[str], package: Path = PACKAGE) -> list[Import]:
    """Every import of an ``rlwg`` module in the file at ``path``; ``modules``: all module names."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    file = path.relative_to(package.parent).as_posix()
    module, is_package = module_name(file), path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [Import(file, node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node, module, is_package)
            if source == "rlwg":  # from rlwg import data: the sub-package named
                found += [Import(file, node.lineno, f"rlwg.{a.name}") for a in node.names]
            else:
                found.append(Import(file, node.lineno, source))
    if _calls_import_module(tree):
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in modules:
                found.append(Import(file, node.lineno, node.value))
    return [i for i in found if i.target == "rlwg" or i.target.startswith("rlwg.")]


def python_files() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


@functools.cache
def all_imports() -> list[Import]:
    files = python_files()
    modules = {module_name(p.relative_to(PACKAGE.parent).as_posix()) for p in files} | {"rlwg._C"}
    return [i for p in files for i in imports_of(p, modules)]


def floor_of(name: str, where: str) -> int:
    if name not in FLOORS:
        raise AssertionError(
            f"{where}: rlwg.{name} has no floor; add it to FLOORS in tests/test_layering.py "
            "(the journey in docs/ARCHITECTURE.md says which)"
        )
    return FLOORS[name]


def upward(imports: list[Import]) -> list[tuple[Import, int, int]]:
    """The imports that point to a higher floor or to a sibling, with the importer's floor and the
    target's."""
    leaks = []
    for imp in imports:
        own_name, target_name = top_name(module_name(imp.file)), top_name(imp.target)
        own = floor_of(own_name, imp.file)
        target = floor_of(target_name, f"{imp.file}:{imp.line}")
        sibling = own_name != target_name and {own_name, target_name} <= SIBLINGS
        if target > own or sibling:
            leaks.append((imp, own, target))
    return leaks


def is_known_by(entry: tuple[str, str], imp: Import) -> bool:
    where, target = entry
    in_place = imp.file == where or (where.endswith("/") and imp.file.startswith(where))
    return in_place and top_name(imp.target) == target


def is_known(imp: Import) -> bool:
    return any(is_known_by(entry, imp) for entry in KNOWN)


def describe(imp: Import, own: int, target: int) -> str:
    return (
        f"{imp.file}:{imp.line} imports {imp.target}: floor {own} "
        f"({top_name(module_name(imp.file)) or 'rlwg'}) -> floor {target} "
        f"({top_name(imp.target)})"
    )


def test_every_top_level_name_has_a_floor():
    names = {p.stem for p in PACKAGE.glob("*.py") if p.name != "__init__.py"}
    names |= {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    missing = sorted(names - set(FLOORS))
    assert not missing, f"rlwg.{missing} not in FLOORS of tests/test_layering.py: give each its floor"
    stale = sorted(set(FLOORS) - names - {"", "_C"})
    assert not stale, f"FLOORS names {stale}, which are no longer under rlwg/: remove them"


def test_no_import_points_up_the_journey():
    leaks = [describe(*leak) for leak in upward(all_imports()) if not is_known(leak[0])]
    assert not leaks, (
        "imports pointing to a higher floor or a sibling stage (move the shared code down):\n"
        + "\n".join(leaks)
    )


def test_known_leaks_still_exist():
    leaks = [leak[0] for leak in upward(all_imports())]
    stale = [entry for entry in sorted(KNOWN) if not any(is_known_by(entry, imp) for imp in leaks)]
    assert not stale, f"KNOWN lists leaks that no longer exist, remove them: {stale}"


def test_programs_are_the_top_floor_only():
    """A program (a module with ``if __name__ == "__main__"``) lives directly in rlwg/, on floor 7."""
    misplaced = []
    for path in python_files():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        runs = any(
            isinstance(n, ast.If)
            and isinstance(n.test, ast.Compare)
            and isinstance(n.test.left, ast.Name)
            and n.test.left.id == "__name__"
            for n in tree.body
        )
        name = module_name(path.relative_to(PACKAGE.parent).as_posix())
        if (runs or path.name == "__main__.py") and FLOORS.get(top_name(name)) != 7:
            misplaced.append(str(path.relative_to(PACKAGE.parent)))
    assert not misplaced, f"command-line programs inside library stages (move them to rlwg/): {misplaced}"


# The checker itself, on sources with known answers.


def _write(root: Path, rel: str, text: str) -> Path:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def fake_package(tmp_path):
    return tmp_path / "rlwg"


def test_checker_finds_every_kind_of_import(fake_package):
    _write(fake_package, "__init__.py", "")
    _write(fake_package, "data/__init__.py", "")
    _write(fake_package, "evaluation/__init__.py", "")
    _write(fake_package, "evaluation/regimes.py", "")
    src = _write(
        fake_package,
        "data/mod.py",
        "import os\n"
        "from rlwg.geometry import x\n"  # down: allowed
        "from rlwg.evaluation.regimes import RegimeSource\n"  # line 3: up
        "def f():\n"
        "    import rlwg.training.grpo\n"  # line 5: up, inside a function
        "    from ..evaluation import regimes\n"  # line 6: relative, up
        "    from rlwg import rewards, models\n",  # line 7: rewards up, models same floor
    )
    modules = {"rlwg", "rlwg.data", "rlwg.data.mod", "rlwg.evaluation", "rlwg.evaluation.regimes"}
    found = imports_of(src, modules, fake_package)
    assert [(i.line, i.target) for i in found] == [
        (2, "rlwg.geometry"),
        (3, "rlwg.evaluation.regimes"),
        (5, "rlwg.training.grpo"),
        (6, "rlwg.evaluation"),
        (7, "rlwg.rewards"),
        (7, "rlwg.models"),
    ]
    leaks = [(i.line, own, target) for i, own, target in upward(found)]
    assert leaks == [(3, 2, 6), (5, 2, 6), (6, 2, 6), (7, 2, 5)]
    assert describe(*upward(found)[0]) == (
        "rlwg/data/mod.py:3 imports rlwg.evaluation.regimes: floor 2 (data) -> floor 6 (evaluation)"
    )


def test_checker_keeps_siblings_apart(fake_package):
    src = _write(
        fake_package,
        "evaluation/mod.py",
        "from rlwg.training.common import x\nfrom rlwg.evaluation import y\nfrom rlwg.rewards import z\n",
    )
    found = imports_of(src, set(), fake_package)
    assert [(i.line, own, target) for i, own, target in upward(found)] == [(1, 6, 6)]
    assert describe(*upward(found)[0]).endswith("floor 6 (evaluation) -> floor 6 (training)")


def test_checker_reads_lazy_import_tables(fake_package):
    _write(fake_package, "training/sft.py", "")
    src = _write(
        fake_package,
        "models/__init__.py",
        'import importlib\n_WHERE = {"X": "rlwg.training.sft", "Y": "not.rlwg"}\n'
        "def __getattr__(n):\n    return importlib.import_module(_WHERE[n])\n",
    )
    found = imports_of(src, {"rlwg.models", "rlwg.training.sft"}, fake_package)
    assert [(i.line, i.target) for i in found] == [(2, "rlwg.training.sft")]
    assert [(own, target) for _, own, target in upward(found)] == [(2, 6)]


def test_checker_refuses_a_name_without_a_floor(fake_package):
    src = _write(fake_package, "data/mod.py", "from rlwg.newstage import thing\n")
    with pytest.raises(AssertionError, match=r"rlwg/data/mod.py:1: rlwg.newstage has no floor"):
        upward(imports_of(src, set(), fake_package))


def architecture_floors(text: str) -> dict[str, int]:
    """The floors table of docs/ARCHITECTURE.md's "Floors and programs": ``{name: floor}``, ``""`` for
    the row's "`rlwg` itself"."""
    section = text.split("## Floors and programs", 1)[1].split("\n## ", 1)[0]
    floors: dict[str, int] = {}
    for line in section.splitlines():
        row = re.fullmatch(r"\| (\d+) \| (.*) \|", line.strip())
        if row:
            cell = row.group(2).replace("`rlwg` itself", "``")
            for name in re.findall(r"`([^`]*)`", cell):
                floors[name] = int(row.group(1))
    return floors


def test_architecture_document_has_the_floors_of_this_table():
    documented = architecture_floors(
        (PACKAGE.parent / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    )
    assert documented, "docs/ARCHITECTURE.md has no floors table under 'Floors and programs'"
    names = sorted(set(documented) | set(FLOORS))
    wrong = {n: (documented.get(n), FLOORS.get(n)) for n in names if documented.get(n) != FLOORS.get(n)}
    assert not wrong, f"docs/ARCHITECTURE.md's floor of each name differs from FLOORS' (doc, test): {wrong}"
