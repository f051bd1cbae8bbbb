"""``python -m rlwg.evaluate``: checkpoints in the paper's regimes (section 4.4), Tables 1-2, figures, report.

Example (the shipped SFT model against the two pseudo-checkpoints, on the synthetic world)::

    python -m rlwg.evaluate --checkpoints sft=sft_default copy-x0 oracle \\
        --regimes seen counterfactual unseen --num-sequences 16 --rollouts 2 --out runs/eval

A checkpoint is ``NAME=SPEC`` or a bare ``SPEC`` (named after itself): a shipped weights name
(``sft_default``), an exported ``.safetensors``, a Lightning ``.ckpt`` of SFTModule/GRPOModule, or the
pseudo-checkpoints ``copy-x0`` (repeat x_0) and ``oracle`` (the true render; its T and R are the
evaluator's own error). Results go to ``OUT/results.jsonl``, one record per (checkpoint, regime,
sequence, rollout); ``--resume`` continues an interrupted run (adding checkpoints, regimes or sequences
is allowed; changing what the records mean is refused), and the outcome is the same as one uninterrupted run.

A mistake (a bad number, a missing or empty folder, a checkpoint it cannot read, a frame size the model
cannot cut into patches) is one line naming the argument, with exit status 2, found before anything is
written; a run refused later, before its first record, removes the ``--out`` it created.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import math
import platform
import shlex
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from rlwg.data.regime_source import REGIMES
from rlwg.diffusion import DEFAULT_ETA, DEFAULT_SHIFT, PAPER_NUM_STEPS
from rlwg.evaluation.methods import COPY_X0, ORACLE, build_method
from rlwg.evaluation.regimes import COUNTERFACTUAL_NAMES, build_sources
from rlwg.evaluation.report import select, write_outputs
from rlwg.evaluation.runner import RunSettings, run_evaluation
from rlwg.evaluation.store import ResultStore
from rlwg.files import atomic_write_text
from rlwg.rewards.scores import default_rewards
from rlwg.usage import ArgumentParser, UsageError, count, positive, run_program

# Settings that change what a stored record means: a resumed run must agree on all of them.
FROZEN_SETTINGS = (
    "data", "unseen_data", "split", "counterfactual", "rollouts", "eta", "steps", "shift", "cfg_scale",
    "seed", "evaluator", "dtri_gamma", "size", "sde_steps", "evaluator_inference",
)  # fmt: skip
# what a run stored before a setting existed meant
SETTING_DEFAULTS = {"size": [64, 64], "sde_steps": None, "evaluator_inference": None}


def _json_object(text: str) -> dict:
    """A JSON object on the command line (``--evaluator-inference``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON ({err.msg}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object of option fields, got {text!r}")
    return value


def _name_spec(text: str) -> tuple[str, str]:
    name, sep, spec = text.partition("=")
    if not sep:
        name, spec = Path(text).stem if text not in (COPY_X0, ORACLE) else text, text
    if not name or not spec:
        raise argparse.ArgumentTypeError(f"expected NAME=SPEC or SPEC, got {text!r}")
    if name == "truth":
        raise argparse.ArgumentTypeError("'truth' names the true render in the figures; pick another name")
    return name, spec


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="python -m rlwg.evaluate",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--checkpoints",
        nargs="+",
        type=_name_spec,
        default=[("sft", "sft_default"), (COPY_X0, COPY_X0), (ORACLE, ORACLE)],
        metavar="NAME=SPEC",
        help="methods to evaluate, in table order",
    )
    p.add_argument("--data", default="synthetic", help="'synthetic' or a folder of rlwg.data.sequences")
    p.add_argument("--unseen-data", default=None, help="folder of the unseen regime's sequences (real data)")
    p.add_argument(
        "--split",
        choices=("train", "val", "eval"),
        default="eval",
        help="synthetic world: 'eval' = held-out scenes of the training families (the data module's test "
        "sets), 'train' = the start frames SFT saw (the paper's seen regime)",
    )
    p.add_argument(
        "--size",
        nargs=2,
        type=count(1),
        default=[64, 64],
        metavar=("H", "W"),
        help="frame size the world model and evaluator read (the shipped ones: 64 64); a --data folder "
        "of another size is resized to it, K rescaled with it; the synthetic world is rendered at it",
    )
    p.add_argument("--regimes", nargs="+", choices=REGIMES, default=list(REGIMES))
    p.add_argument("--counterfactual", choices=COUNTERFACTUAL_NAMES, default="mirror")
    p.add_argument(
        "--num-sequences", type=count(1), default=200, help="sequences per regime (the paper: 200)"
    )
    p.add_argument("--rollouts", type=count(1), default=4, help="K stochastic rollouts per sequence")
    p.add_argument("--eta", type=float, default=DEFAULT_ETA, help="sampler stochasticity (0 = ODE)")
    p.add_argument("--steps", type=count(1), default=PAPER_NUM_STEPS, help="sampler steps (the paper: 35)")
    p.add_argument(
        "--sde-steps", type=count(1), default=None,
        help="only the first k steps draw noise (eta > 0), the rest are ODE steps (default: every step)",
    )  # fmt: skip
    p.add_argument(
        "--shift", type=positive, default=DEFAULT_SHIFT, help="timestep shift of the sampler's schedule"
    )
    p.add_argument("--cfg-scale", type=float, default=0.0, help="classifier-free guidance over the actions")
    p.add_argument("--batch-size", type=count(1), default=4, help="sequences scored per evaluator call")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--evaluator",
        default="tiny_geometry",
        help="3D evaluator: shipped TinyGeometryNet weights by name, or 'package.module.Class' "
        "(built without arguments) for an adapter",
    )
    p.add_argument(
        "--evaluator-inference",
        type=_json_object,
        default=None,
        metavar="JSON",
        help="how the 3D evaluator runs: InferenceOptions fields of TinyGeometryNet, e.g. "
        '\'{"compile_refine": true, "cuda_graph": true}\' on a GPU (readings move by about 1e-4 m)',
    )
    p.add_argument(
        "--dtri-gamma", type=positive, default=0.03, help="DTRI inlier threshold (the paper prints 0.0103)"
    )
    p.add_argument(
        "--num-exhibits", type=count(0), default=4, help="sequences per regime drawn in the figures"
    )
    p.add_argument(
        "--train-logs", nargs="*", type=_name_spec, default=[], metavar="NAME=metrics.csv",
        help="Lightning CSVLogger logs for the reward curves",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("runs/evaluate"))
    p.add_argument("--resume", action="store_true", help="continue the run already in --out")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-figures", action="store_true", help="write the tables and report only")
    return p


def _settings_record(args: argparse.Namespace) -> dict:
    d = {k: getattr(args, k) for k in FROZEN_SETTINGS}
    d["checkpoints"] = dict(args.checkpoints)
    return d


def _check_resume(args: argparse.Namespace, run_file: Path) -> dict:
    """The run's settings record to store in ``run.json``, after checking them against a stored run."""
    now = _settings_record(args)
    if not run_file.exists():
        results = args.out / "results.jsonl"
        if results.exists() and results.stat().st_size > 0:
            raise UsageError(
                f"{results} exists but {run_file} does not, so nothing says which settings produced its "
                "records and resuming could mix two runs: use another --out (or delete results.jsonl)"
            )
        return now
    if not args.resume:
        raise UsageError(
            f"{args.out} already holds a run ({run_file}): pass --resume to continue, or another --out"
        )
    try:
        before = json.loads(run_file.read_text())
    except json.JSONDecodeError as err:
        raise UsageError(f"{run_file} is not valid JSON ({err}): use another --out") from None
    diff = [k for k in FROZEN_SETTINGS if before.get(k, SETTING_DEFAULTS.get(k)) != now[k]]
    clash = [n for n, s in now["checkpoints"].items() if before["checkpoints"].get(n, s) != s]
    if diff or clash:
        raise UsageError(
            "--resume with settings that change the stored results: "
            f"{diff + [f'checkpoint {c}' for c in clash]} "
            f"(stored: {[before.get(k) for k in diff]}); use the same values or another --out"
        )
    before["checkpoints"].update(now["checkpoints"])
    return before


def fingerprint(evaluator) -> str:
    """A hash of the evaluator's code and weights: records scored by another evaluator must not mix. The
    code is the evaluator's module and, for one of rlwg's, every module of ``rlwg/evaluators/`` and
    ``rlwg/geometry/`` beside it (the refinement and camera geometry it calls)."""
    h = hashlib.sha1()
    source = getattr(sys.modules.get(type(evaluator).__module__), "__file__", None)
    if source is not None:
        package = Path(__file__).resolve().parent
        files = [Path(source).resolve()]
        if package in files[0].parents:
            files += sorted((package / "evaluators").glob("*.py")) + sorted(
                (package / "geometry").glob("*.py")
            )
        for path in dict.fromkeys(files):
            h.update(path.read_bytes())
    if isinstance(evaluator, torch.nn.Module):
        for name, tensor in sorted(evaluator.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def _geometry_evaluator(spec: str, device: str):
    """The frozen 3D evaluator that reads the rollouts (the oracle one would ignore their pixels)."""
    module, _, cls = spec.rpartition(".")
    if module:
        evaluator = getattr(importlib.import_module(module), cls)()
        return evaluator.to(device) if hasattr(evaluator, "to") else evaluator
    from rlwg.evaluators.tiny_geometry import load_pretrained

    return load_pretrained(spec, device=device)


def resize_notes(sources, size: tuple[int, int]) -> list[str]:
    """A line per sequence folder whose stored frames are not ``size`` (they are resized, K with them)."""
    notes, seen = [], set()
    for source in sources:
        for seq in getattr(source.base, "sequences", []):  # SequenceFolderDataset's folders
            if (seq.H, seq.W) != tuple(size) and seq.folder not in seen:
                seen.add(seq.folder)
                notes.append(
                    f"{seq.folder}: frames of {seq.H} x {seq.W} resized to {size[0]} x {size[1]} "
                    "(anti-aliased; K rescaled with them) for the model and evaluator"
                )
    return notes


def _lora_checkpoint(spec: str) -> bool:
    """Whether ``spec`` is a Lightning checkpoint of a LoRA run (its weights hold unmerged adapters)."""
    if not spec.endswith(".ckpt") or not Path(spec).is_file():
        return False
    from rlwg.files import load_torch

    ckpt = load_torch(spec, map_location="cpu", mmap=True, weights_only=False)
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    return isinstance(state, dict) and any(".lora_A." in key for key in state)


def _load_methods(args: argparse.Namespace) -> list:
    """The methods of ``--checkpoints``; a spec that cannot be read is a :class:`UsageError` naming it."""
    methods = []
    for name, spec in args.checkpoints:
        where = f"--checkpoints {name}={spec}"
        if _lora_checkpoint(spec):
            export = str(Path(spec).with_suffix("")) + "_merged"
            raise UsageError(
                f"{where} is a checkpoint of a LoRA run, whose adapters are not merged: export it first, "
                f'python -c "from rlwg.training.grpo import GRPOModule; '
                f"GRPOModule.load_from_checkpoint('{spec}').export('{export}')\", and pass "
                f"{name}={export}.safetensors (fit's --model.init_args.export_path writes one at the end)"
            )
        try:
            method = build_method(
                name, spec, num_steps=args.steps, eta=args.eta, shift=args.shift,
                cfg_scale=args.cfg_scale, device=args.device, sde_steps=args.sde_steps,
            )  # fmt: skip
        except FileNotFoundError as err:
            raise UsageError(
                f"{where}: {err}; a checkpoint is a shipped name (sft_default), an exported .safetensors, "
                "a run's .ckpt, copy-x0 or oracle"
            ) from err
        except (ValueError, OSError, KeyError) as err:
            raise UsageError(f"{where}: {err}") from err
        model = getattr(method, "model", None)
        patch = getattr(model, "patch_size", None)
        if isinstance(patch, int):
            multiple = patch * int(getattr(model, "spatial_compression", 1))
            if args.size[0] % multiple or args.size[1] % multiple:
                raise UsageError(
                    f"--size {args.size[0]} {args.size[1]}: {name} cuts frames into {multiple} x {multiple} "
                    f"patches, so H and W must be multiples of {multiple} (the shipped models: --size 64 64; "
                    "a --data folder of another size is resized to --size)"
                )
        methods.append(method)
    return methods


def _sampling_line(args: argparse.Namespace, sources) -> str:
    """What was sampled: the sequences each regime really had, and the cap where a regime had fewer."""
    counts = {s.regime: min(args.num_sequences, len(s)) for s in sources}
    if len(set(counts.values())) == 1:
        sequences = f"{next(iter(counts.values()))} sequences"
    else:
        sequences = "sequences " + ", ".join(f"{r} {n}" for r, n in counts.items())
    short = [r for r, n in counts.items() if n < args.num_sequences]
    capped = (
        f" (asked {args.num_sequences} per regime; {', '.join(short)} had fewer, so capped at what "
        f"the data holds)"
        if short
        else ""
    )
    return (
        f"{sequences} x {args.rollouts} rollouts{capped}, {args.steps} steps, eta {args.eta}"
        f"{'' if args.sde_steps is None else f' on the first {args.sde_steps}'}, "
        f"shift {args.shift}, cfg {args.cfg_scale}, seed {args.seed}"
    )


def main(argv: Sequence[str] | None = None) -> Path:
    parser = build_parser()
    args = parser.parse_args(argv)
    names = [n for n, _ in args.checkpoints]
    if len(set(names)) != len(names):
        parser.error(f"argument --checkpoints: names must be unique, got {names}")
    for option in ("eta", "shift", "cfg_scale", "dtri_gamma"):  # NaN would mark every record invalid
        if not math.isfinite(getattr(args, option)):
            parser.error(
                f"argument --{option.replace('_', '-')}: must be a finite number, got {getattr(args, option)}"
            )
    if args.eta < 0:
        parser.error(f"argument --eta: must be >= 0 (0: the deterministic ODE), got {args.eta}")
    if args.sde_steps is not None and args.sde_steps > args.steps:
        parser.error(f"argument --sde-steps: at most --steps ({args.steps}), got {args.sde_steps}")
    height, width = args.size
    if height < 8 or width < 8:
        parser.error(f"argument --size: frames must be at least 8 x 8 pixels, got {height} {width}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"argument --out: {args.out} is a file; give a folder (it is created)")
    settings = RunSettings(args.num_sequences, args.rollouts, args.batch_size, args.seed, args.num_exhibits)
    run_file = args.out / "run.json"
    run_record = _check_resume(args, run_file)
    started = time.perf_counter()

    from rlwg.evaluators.proxy_video import ProxyVideoQuality

    try:
        sources = build_sources(
            args.data,
            args.regimes,
            args.counterfactual,
            num_sequences=args.num_sequences,
            split=args.split,
            unseen_data=args.unseen_data,
            options={"height": height, "width": width},
        )
    except (ValueError, OSError) as err:
        flag = "--unseen-data" if args.unseen_data and str(args.unseen_data) in str(err) else "--data"
        hint = " (--split picks train, val or eval)" if "split" in str(err) else ""
        raise UsageError(f"{flag}: {err}{hint}") from err
    # a trajectory without metric scale (a video's SLAM poses) is compared after least-squares alignment
    scale_free = any(getattr(s.base, "metric_scale", True) is False for s in sources)
    reward_options = {"dtri": {"gamma": args.dtri_gamma}} | (
        {"trans": {"scale": "lstsq"}} if scale_free else {}
    )
    for note in resize_notes(sources, (height, width)):
        print(f"[rlwg.evaluate] {note}", file=sys.stderr)
    methods = _load_methods(args)
    try:
        geometry_evaluator = _geometry_evaluator(args.evaluator, args.device)
    except (ValueError, OSError, ImportError, AttributeError) as err:
        raise UsageError(f"--evaluator {args.evaluator}: {err}") from err
    from rlwg.evaluators.tiny_geometry import configure_evaluator

    try:
        configure_evaluator(
            geometry_evaluator, args.evaluator_inference, "rlwg.evaluate", "--evaluator-inference"
        )
    except ValueError as err:
        raise UsageError(str(err)) from err
    stamp = fingerprint(geometry_evaluator)
    if run_record.setdefault("evaluator_fingerprint", stamp) != stamp:
        raise UsageError(
            f"the 3D evaluator's code or weights changed since {args.out} was started "
            f"({run_record['evaluator_fingerprint']} -> {stamp}): its records would mix two evaluators; "
            "use another --out"
        )
    # written once everything loaded, so a typo in a checkpoint path leaves no run behind
    fresh_out = not args.out.exists()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_file, json.dumps(run_record, indent=2, sort_keys=True) + "\n")
    except OSError as err:
        raise UsageError(f"--out {args.out} cannot be written ({err.strerror}: {err.filename})") from None
    store = ResultStore(args.out / "results.jsonl")
    try:
        generated = run_evaluation(
            methods,
            sources,
            store,
            settings,
            geometry_evaluator,
            ProxyVideoQuality(),
            default_rewards(reward_options),
            exhibits_dir=args.out / "exhibits",
            progress=not args.no_progress,
            log=lambda msg: print(msg, file=sys.stderr),
        )
    except (ValueError, OSError) as err:
        if not fresh_out or store.records():
            raise  # a fault of a run that has results: they stay for --resume
        shutil.rmtree(args.out, ignore_errors=True)
        raise UsageError(f"{err} (nothing was written)") from err
    wall = time.perf_counter() - started
    records = select(store.records(), names, args.regimes, args.num_sequences)
    header = {
        "command": "python -m rlwg.evaluate " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "checkpoints": ", ".join(f"`{n}` = `{s}`" for n, s in args.checkpoints),
        "data": (
            f"synthetic world (split {args.split})"
            if args.data == "synthetic"
            else f"sequence folder {args.data}"
            + (f", unseen: {args.unseen_data}" if args.unseen_data else "")
        )
        + f", {height} x {width} frames, regimes {', '.join(args.regimes)}, "
        f"counterfactual = {args.counterfactual}",
        "sampling": _sampling_line(args, sources),
        "evaluators": f"3D: {args.evaluator}, video: ProxyVideoQuality, DTRI gamma {args.dtri_gamma}"
        + ("; T after least-squares scale alignment (the data has no metric scale)" if scale_free else ""),
        "this call": f"{generated} rollouts generated in {wall:.1f} s on {args.device} "
        f"({platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads)",
    }
    report = write_outputs(
        records,
        args.out,
        names,
        args.regimes,
        train_logs=dict(args.train_logs),
        exhibits_dir=args.out / "exhibits",
        header=header,
        draw_figures=not args.no_figures,
        data=args.data,
    )
    from rlwg.evaluation.tables import TABLE1_METRICS, dash_notes, summarize, table1_rows
    from rlwg.text_tables import print_table

    summary = summarize(records)
    header_row, rows = table1_rows(summary, names, args.regimes)
    if rows:
        print_table(
            header_row, rows, title="Table 1: mean over sequences and rollouts (T, R lower; V, DTRI higher)"
        )
        notes = dash_notes(summary, TABLE1_METRICS, names, args.regimes).strip()
        if notes:
            print(notes)
    print(f"[rlwg.evaluate] {len(records)} records, report at {report}", file=sys.stderr)
    return report


if __name__ == "__main__":
    run_program(main, "rlwg.evaluate")
