"""The structured decision log: one JSON line per decision of any layer.

Each record: ``t_s`` (daemon time), ``wall_time`` (Unix), ``layer`` (sizing, tp_window, switch,
cooling, dvfs, safety, override, ...), ``inputs`` (a summary), ``output``, ``solve_ms``,
``feasible`` and ``reason``. The REST API and the report read the in-memory tail
(:meth:`DecisionLog.tail`); a written file is read back with :func:`read_decisions`.
"""

from __future__ import annotations

import json
import os
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any


@dataclass(slots=True)
class Decision:
    t_s: float
    layer: str
    output: dict[str, Any]
    inputs: dict[str, Any] = field(default_factory=dict)
    solve_ms: float | None = None
    feasible: bool = True
    reason: str = ""
    wall_time: float | None = None

    def to_json(self) -> str:
        return json.dumps(
            {
                "t_s": round(self.t_s, 3),
                "wall_time": self.wall_time,
                "layer": self.layer,
                "inputs": self.inputs,
                "output": self.output,
                "solve_ms": None if self.solve_ms is None else round(self.solve_ms, 3),
                "feasible": self.feasible,
                "reason": self.reason,
            },
            separators=(",", ":"),
            default=_default,
        )


def _default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


class DecisionLog:
    """Append-only decision log: JSON lines on disk (optional) and a bounded in-memory tail."""

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        keep_last: int = 10_000,
        append: bool = True,
        flush_each: bool = True,
    ):
        """``append``: a live daemon's log goes on across restarts; a simulated run's log
        (``append=False``) holds that run only. ``flush_each``: every record reaches the file
        at once (a live log is read with ``tail -f`` and must survive a SIGKILL); a simulated
        run, which writes thousands per second, buffers."""
        self.path = Path(path) if path is not None else None
        self._flush_each = flush_each
        self._tail: deque[Decision] = deque(maxlen=keep_last)
        self._fh: IO[str] | None = None
        self.counts: dict[str, int] = {}
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a" if append else "w", buffering=1 << 16)

    def record(self, d: Decision) -> Decision:
        self._tail.append(d)
        self.counts[d.layer] = self.counts.get(d.layer, 0) + 1
        if self._fh is not None:
            self._fh.write(d.to_json() + "\n")
            if self._flush_each:
                self._fh.flush()
        return d

    def tail(self, layer: str | None = None, n: int = 100) -> list[Decision]:
        items = [d for d in self._tail if layer is None or d.layer == layer]
        return items[-n:]

    def last(self, layer: str) -> Decision | None:
        for d in reversed(self._tail):
            if d.layer == layer:
                return d
        return None

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_decisions(path: str | os.PathLike[str], layer: str | None = None) -> Iterator[dict]:
    """Read a decision log back; raises ValueError naming the line of a corrupt record."""
    with Path(path).open() as fh:
        for i, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{i}: corrupt decision record: {e.msg}") from None
            if layer is None or rec.get("layer") == layer:
                yield rec
