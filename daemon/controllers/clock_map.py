"""Requested clock levels (the profile's, e.g. the paper's 1000-1800 MHz) -> clocks the GPU applies.

Rule (``mode="snap_down"``, the default): each requested clock r becomes the highest supported
clock <= r; a request above the device maximum is clamped to it, one below the minimum is raised
to the minimum. With ``mode="ratio"`` the requested range is scaled first: r' = r * ratio (by
default ratio = device max / highest request, so the top level lands on the device maximum), then
snapped down the same way.

Levels that collapse onto one applied clock become one DVFS row. The device runs at the applied
clock, so the row measured closest to it is the best estimate of what the job will see: among
the collapsing requests the one whose (scaled) requested clock is nearest the applied clock
represents it (ties: the lower request). Mixing rows (e.g. one level's power with another's
latency) would describe no operating point. Every request is kept in ``levels`` with its applied
clock and a note, for the start-up log.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from daemon.controllers.dvfs import DvfsRows

V100_SXM2_MAX_MHZ = 1530
V100_SXM2_MIN_MHZ = 135
V100_SXM2_DEFAULT_APP_MHZ = 1312
V100_PCIE_MAX_MHZ = 1380
V100_MEMORY_MHZ = 877

MapMode = Literal["snap_down", "ratio"]


def stepped_clocks_mhz(min_mhz: int, max_mhz: int, step_mhz: float) -> tuple[int, ...]:
    """Clocks min + k*step (floored to whole MHz) up to max, descending (NVML's order)."""
    if step_mhz <= 0 or min_mhz <= 0 or max_mhz < min_mhz:
        raise ValueError("need 0 < min_mhz <= max_mhz and step_mhz > 0")
    n = int((max_mhz - min_mhz) / step_mhz + 1e-9)
    out = {int(min_mhz + k * step_mhz + 1e-9) for k in range(n + 1)}
    out.add(int(max_mhz))
    return tuple(sorted(out, reverse=True))


def v100_sxm2_clocks_mhz() -> tuple[int, ...]:
    """A realistic V100-SXM2 graphics clock list at the 877 MHz memory clock.

    135-1530 MHz in 7.5 MHz steps floored to whole MHz (1530, 1522, 1515, 1507, ..., 1312, ...,
    142, 135): 187 clocks, as ``nvidia-smi -q -d SUPPORTED_CLOCKS`` lists them.
    """
    return stepped_clocks_mhz(V100_SXM2_MIN_MHZ, V100_SXM2_MAX_MHZ, 7.5)


@dataclass(frozen=True, slots=True)
class ClockLevel:
    """One requested level and what the device applies for it."""

    requested_mhz: int
    applied_mhz: int
    note: str

    def describe(self) -> str:
        return f"requested {self.requested_mhz} MHz -> applied {self.applied_mhz} MHz ({self.note})"


@dataclass(frozen=True, slots=True)
class ClockMap:
    """Requested levels mapped onto a device's supported clocks.

    ``applied_mhz`` are the distinct applied clocks, ascending; ``source_index[i]`` is the index
    (into the requested levels) of the profile row that represents ``applied_mhz[i]``.
    """

    supported_mhz: tuple[int, ...]
    levels: tuple[ClockLevel, ...]
    mode: MapMode
    ratio: float
    applied_mhz: tuple[int, ...]
    source_index: tuple[int, ...]

    @property
    def requested_mhz(self) -> tuple[int, ...]:
        return tuple(lv.requested_mhz for lv in self.levels)

    def applied_for(self, requested_mhz: int) -> int:
        """The applied clock of a requested level (``KeyError`` if it was not requested)."""
        for lv in self.levels:
            if lv.requested_mhz == requested_mhz:
                return lv.applied_mhz
        raise KeyError(f"{requested_mhz} MHz is not a requested level of this clock map")

    def collapse(self, column: Sequence[float]) -> tuple[float, ...]:
        """A profile column aligned with the requested levels -> aligned with ``applied_mhz``."""
        if len(column) != len(self.levels):
            raise ValueError(
                f"profile column has {len(column)} rows, clock map has {len(self.levels)} levels"
            )
        return tuple(float(column[i]) for i in self.source_index)

    def dvfs_rows(
        self, latency_s: Sequence[float], power_w: Sequence[float], temp_c: Sequence[float]
    ) -> DvfsRows:
        """A DVFS table over the applied clocks from rows aligned with the requested levels."""
        lat, pw, temp = self.collapse(latency_s), self.collapse(power_w), self.collapse(temp_c)
        return DvfsRows(self.applied_mhz, lat, pw, temp)

    dvfs_table = dvfs_rows  # alias used by daemon/core

    def describe(self) -> list[str]:
        """One line per requested level, plus one per collapsed group (for the start-up log)."""
        lines = [lv.describe() for lv in self.levels]
        for applied, src in zip(self.applied_mhz, self.source_index, strict=True):
            group = [lv.requested_mhz for lv in self.levels if lv.applied_mhz == applied]
            if len(group) > 1:
                lines.append(
                    f"levels {group} MHz collapse onto {applied} MHz; using the row measured "
                    f"at {self.levels[src].requested_mhz} MHz"
                )
        return lines


def snap_down_mhz(target_mhz: float, supported_ascending: Sequence[int]) -> int:
    """Highest supported clock <= target; the minimum when the target is below it."""
    i = bisect.bisect_right(supported_ascending, target_mhz + 1e-9)
    return int(supported_ascending[max(i - 1, 0)])


def build_clock_map(
    requested_mhz: Sequence[int],
    supported_mhz: Sequence[int],
    *,
    mode: MapMode = "snap_down",
    ratio: float | None = None,
) -> ClockMap:
    """Map requested levels onto ``supported_mhz`` (any order) by the module's rule."""
    if not requested_mhz:
        raise ValueError("no requested clock levels")
    if not supported_mhz:
        raise ValueError("the device reports no supported graphics clocks")
    req = [int(r) for r in requested_mhz]
    if len(set(req)) != len(req):
        raise ValueError(f"requested clock levels must be distinct; got {req}")
    if any(r <= 0 for r in req):
        raise ValueError(f"requested clock levels must be positive; got {req}")
    asc = sorted({int(c) for c in supported_mhz})
    lo, hi = asc[0], asc[-1]
    if mode == "snap_down":
        if ratio is not None:
            raise ValueError("ratio applies only to mode='ratio'")
        k = 1.0
    elif mode == "ratio":
        k = hi / max(req) if ratio is None else float(ratio)
        if not k > 0:
            raise ValueError(f"clock ratio must be > 0; got {k}")
    else:
        raise ValueError(f"unknown clock map mode {mode!r}; expected 'snap_down' or 'ratio'")

    levels: list[ClockLevel] = []
    for r in req:
        target = r * k
        applied = snap_down_mhz(target, asc)
        if target > hi:
            note = f"clamped to device max {hi} MHz"
        elif target < lo:
            note = f"raised to device min {lo} MHz"
        elif abs(applied - target) < 1e-9:
            note = "exact"
        else:
            note = f"snapped down from {target:.1f} MHz"
        if mode == "ratio":
            note = f"ratio x{k:.4f}, {note}"
        levels.append(ClockLevel(r, applied, note))

    applied_sorted = tuple(sorted({lv.applied_mhz for lv in levels}))
    source: list[int] = []
    for a in applied_sorted:
        group = [i for i, lv in enumerate(levels) if lv.applied_mhz == a]
        source.append(min(group, key=lambda i: (abs(levels[i].requested_mhz * k - a), req[i])))
    return ClockMap(
        supported_mhz=tuple(reversed(asc)),
        levels=tuple(levels),
        mode=mode,
        ratio=k,
        applied_mhz=applied_sorted,
        source_index=tuple(source),
    )
