"""Files that are either whole or absent: atomic writes, stale-temp cleanup, loaders that name the file.

A writer puts its bytes in a hidden temp beside the destination, ``.<name>.rlwg-tmp-<pid>-<random>``
(same folder, so the final ``os.replace`` is a rename on one file system and never a copy), syncs
it, then renames it over the destination. A process killed mid-write leaves only such a temp;
:func:`remove_stale_temps` deletes the ones whose writing process is gone, and every writer of
rlwg calls it on its destination folder before writing.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

TEMP_TAG = ".rlwg-tmp-"
_TEMP = re.compile(r"^\..+\.rlwg-tmp-(\d+)-[0-9a-f]{8}$")


def temp_path(destination: str | os.PathLike) -> Path:
    """A fresh hidden temp path beside ``destination``, tagged with this process's id."""
    dest = Path(destination)
    return dest.with_name(f".{dest.name}{TEMP_TAG}{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the temps in ``folder`` left by writers that no longer run; returns what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for entry in folder.iterdir():
        match = _TEMP.match(entry.name)
        if match is None or _alive(int(match.group(1))):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a directory be opened
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_file(destination: str | os.PathLike, *, clean: bool = True, sync: bool = True) -> Iterator[Path]:
    """``with atomic_file(dest) as tmp: write(tmp)``: ``dest`` appears whole when the block ends, or
    not at all (an exception removes the temp, a kill leaves it to :func:`remove_stale_temps`).

    ``clean=False`` skips the stale-temp sweep of the folder (a cache of many files sweeps once at
    start instead); ``sync=False`` skips the fsyncs (a cache that can be rebuilt).
    """
    dest = Path(destination)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if clean:
        remove_stale_temps(dest.parent)
    tmp = temp_path(dest)
    try:
        yield tmp
        if sync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if sync:
        _fsync_dir(dest.parent)


def atomic_write_bytes(destination: str | os.PathLike, data: bytes) -> Path:
    with atomic_file(destination) as tmp:
        tmp.write_bytes(data)
    return Path(destination)


def atomic_write_text(destination: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(destination, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_folder(destination: str | os.PathLike) -> Iterator[Path]:
    """``with atomic_folder(dest) as tmp: fill(tmp)``: the folder ``dest`` is replaced by ``tmp`` when the
    block ends. An existing ``dest`` is moved aside first and deleted after the swap, so at every
    instant ``dest`` is the old folder, absent, or the new one, never a half-written mix."""
    dest = Path(destination)
    if dest.exists() and not dest.is_dir():
        raise NotADirectoryError(
            f"{dest} is a file, not a folder: a folder write would replace it; remove it or give another path"
        )
    dest.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(dest.parent)
    tmp = temp_path(dest)
    tmp.mkdir()
    try:
        yield tmp
        old = None
        if dest.exists():
            old = temp_path(dest)
            os.replace(dest, old)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(dest.parent)


def sha256_file(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_safetensors(path: str | os.PathLike, *, sha256: str | None = None, recorded_in=None) -> dict:
    """The tensors of a ``.safetensors`` file; a missing, truncated or corrupt file raises naming it.

    ``sha256``: the digest recorded when the file was written (``recorded_in`` names where, for the
    message); a file whose bytes differ is refused."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(
            f"{path} is not a readable .safetensors file ({err}); it is truncated or corrupt "
            "(an interrupted copy or export?): export or download it again"
        ) from err
    if sha256 is not None and sha256_file(path) != sha256:
        where = f" in {recorded_in}" if recorded_in else ""
        raise ValueError(
            f"{path} is damaged or was replaced: its SHA-256 is not the one recorded{where} when it was "
            "written (a bad copy, a disk fault, or weights of another export); export or download it again"
        )
    return tensors


# (resolved path, size, mtime) of the torch files whose CRC-32s this process has checked
_CHECKED: set[tuple[str, int, int]] = set()


def check_zip_crc(path: str | os.PathLike, *, remedy: str = "write or download it again") -> None:
    """Raise, naming ``path`` and the damaged entry, unless every entry of the zip archive ``path`` (what
    ``torch.save`` writes) has the CRC-32 recorded when it was written. ``torch.load`` does not check
    them, so flipped bytes would load as other numbers. A file that is not a zip archive is left to its
    loader; a file checked once by this process, unchanged since, is not read again."""
    import zipfile

    path = Path(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key in _CHECKED or not zipfile.is_zipfile(path):
        return
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                with archive.open(info) as entry:
                    while entry.read(1 << 24):
                        pass
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as err:
        raise ValueError(
            f"{path} is damaged: {err} (its bytes are not the ones written; a bad copy or disk): {remedy}"
        ) from err
    _CHECKED.add(key)


def load_torch(path: str | os.PathLike, *, remedy: str = "write or download it again", **kwargs):
    """``torch.load(path, **kwargs)`` after :func:`check_zip_crc`; a missing, truncated, corrupt or
    damaged file raises naming it + ``remedy``."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    check_zip_crc(path, remedy=remedy)
    try:
        return torch.load(path, **kwargs)
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, pickle.UnpicklingError) as err:
        raise ValueError(
            f"{path} is not a readable torch file ({type(err).__name__}: {err}); it is truncated or corrupt: "
            f"{remedy}"
        ) from err


def read_json(path: str | os.PathLike) -> dict:
    """A JSON object from ``path``; unreadable JSON raises naming the file."""
    import json

    path = Path(path)
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}); restore or re-export it") from err
    if not isinstance(value, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(value).__name__}")
    return value
