"""The results store: one JSON-lines file of per-sequence, per-rollout results.

Every record is keyed by ``(checkpoint, regime, index, rollout)``; a resumed run reads the file back and
skips what is done, so an interrupted evaluation and an uninterrupted one end with the same records.
Floats go through ``json`` with ``repr`` precision, which round-trips exactly.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

Key = tuple[str, str, int, int]
KEY_FIELDS = ("checkpoint", "regime", "index", "rollout")


def record_key(record: dict[str, Any]) -> Key:
    missing = [f for f in KEY_FIELDS if f not in record]
    if missing:
        raise KeyError(f"result record lacks the key fields {missing}: {sorted(record)}")
    return (str(record["checkpoint"]), str(record["regime"]), int(record["index"]), int(record["rollout"]))


def _finite_or_none(value: Any) -> Any:
    """NaN/inf are not JSON; an invalid rollout's metric is stored as ``null`` and skipped by the tables."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


class ResultStore:
    """Append-only JSON-lines store; later records of the same key replace earlier ones on load."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._records: dict[Key, dict[str, Any]] = {}
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        data = self.path.read_bytes()
        # A run killed mid-write leaves a last line without its newline: drop it so appends stay valid.
        complete = data[: data.rfind(b"\n") + 1]
        if len(complete) != len(data):
            with open(self.path, "r+b") as f:
                f.truncate(len(complete))
        for n, line in enumerate(complete.decode("utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(
                    f"{self.path}:{n} is not a JSON record ({err}); delete the line or the file"
                ) from err
            self._records[record_key(record)] = record

    def __contains__(self, key: Key) -> bool:
        return key in self._records

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.records())

    def records(self) -> list[dict[str, Any]]:
        """All records sorted by key, so everything computed from them is independent of write order."""
        return [self._records[k] for k in sorted(self._records)]

    def add(self, records: Iterable[dict[str, Any]]) -> None:
        lines = []
        for record in records:
            clean = {k: _finite_or_none(v) for k, v in record.items()}
            self._records[record_key(clean)] = clean
            lines.append(json.dumps(clean, sort_keys=True) + "\n")
        if not lines:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.writelines(lines)
            f.flush()
            os.fsync(f.fileno())
