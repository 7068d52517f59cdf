"""The profile file format: what the controllers know about one GPU / model pair.

A profile is a versioned JSON document (``"format": "coolserve-profile", "version": 1``):

* ``clocks_mhz``: the profiled clock set, ascending (the paper's 1000-1800 MHz; mapping onto a
  device's supported clocks happens in ``daemon/controllers/clock_map.py``).
* ``default_clock_mhz``: the device's default application clock (the baseline policy's clock).
* ``latency_bound_s``: per job class S/M/L, the end-to-end latency bound (SLO) of eq. 10.
* ``dvfs[tp][class]``: per TP degree and class, arrays aligned with ``clocks_mhz``:
  ``latency_s`` (end-to-end latency of one job of that class), ``power_w`` (**per GPU**, each GPU
  of the pool while serving that class at that clock) and ``temp_c`` (GPU die temperature).
* ``pools[tp]``: per TP degree, ``capacity_tokens_per_s`` (total = context + generated tokens per
  second at saturation for the reference token mix, the unit of the paper's C_m),
  ``busy_power_w`` and ``idle_power_w`` (**per pool**, the sum over its ``tp`` GPUs, at
  ``reference_clock_mhz``), ``temp_c`` (GPU die temperature when busy).
* ``source``: free-form strings saying where each number comes from.

Load with :func:`load_profile` / :func:`load_default_profile`; every error names the field.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daemon.job_classes import CLASSES, JobClass

FORMAT_NAME = "coolserve-profile"
FORMAT_VERSION = 1
DEFAULT_PROFILE_PATH = Path(__file__).resolve().parent / "profiles" / "v100_llama2_7b.json"

_TOP_KEYS = {
    "format",
    "version",
    "name",
    "gpu",
    "model",
    "clocks_mhz",
    "default_clock_mhz",
    "latency_bound_s",
    "dvfs",
    "pools",
    "source",
}
_DVFS_KEYS = ("latency_s", "power_w", "temp_c")
_POOL_KEYS = (
    "capacity_tokens_per_s",
    "busy_power_w",
    "idle_power_w",
    "temp_c",
    "reference_clock_mhz",
)


class ProfileError(ValueError):
    """An invalid profile file; the message names the offending field."""


@dataclass(frozen=True)
class DvfsTable:
    """One (TP, class) row set, arrays aligned with ``Profile.clocks_mhz``.

    ``power_w`` is per GPU; ``latency_s`` is one job's end-to-end latency; ``temp_c`` the GPU die.
    """

    latency_s: np.ndarray
    power_w: np.ndarray
    temp_c: np.ndarray


@dataclass(frozen=True)
class PoolProfile:
    """Pool-level profile of one TP degree; powers are per pool (sum over its GPUs)."""

    tp: int
    capacity_tokens_per_s: float
    busy_power_w: float
    idle_power_w: float
    temp_c: float
    reference_clock_mhz: float

    @property
    def busy_power_per_gpu_w(self) -> float:
        return self.busy_power_w / self.tp

    @property
    def idle_power_per_gpu_w(self) -> float:
        return self.idle_power_w / self.tp


@dataclass(frozen=True)
class Profile:
    name: str
    gpu: str
    model: str
    clocks_mhz: tuple[int, ...]
    default_clock_mhz: int
    latency_bound_s: dict[JobClass, float]
    dvfs: dict[int, dict[JobClass, DvfsTable]] = field(repr=False)
    pools: dict[int, PoolProfile] = field(repr=False)
    source: dict[str, str] = field(default_factory=dict, repr=False)

    @property
    def tps(self) -> tuple[int, ...]:
        """TP degrees with a profile, ascending."""
        return tuple(sorted(self.pools))

    def dvfs_table(self, tp: int, cls: JobClass) -> DvfsTable:
        try:
            return self.dvfs[int(tp)][JobClass(cls)]
        except KeyError:
            raise KeyError(
                f"profile {self.name!r} has no DVFS table for TP{tp} class {JobClass(cls).name}; "
                f"TP degrees: {sorted(self.dvfs)}"
            ) from None

    def pool(self, tp: int) -> PoolProfile:
        try:
            return self.pools[int(tp)]
        except KeyError:
            raise KeyError(
                f"profile {self.name!r} has no pool profile for TP{tp}; TP degrees: {self.tps}"
            ) from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "name": self.name,
            "gpu": self.gpu,
            "model": self.model,
            "clocks_mhz": list(self.clocks_mhz),
            "default_clock_mhz": self.default_clock_mhz,
            "latency_bound_s": {c.name: self.latency_bound_s[c] for c in CLASSES},
            "dvfs": {
                str(tp): {
                    c.name: {k: [float(v) for v in getattr(t, k)] for k in _DVFS_KEYS}
                    for c, t in sorted(rows.items())
                }
                for tp, rows in sorted(self.dvfs.items())
            },
            "pools": {
                str(tp): {k: float(getattr(p, k)) for k in _POOL_KEYS}
                for tp, p in sorted(self.pools.items())
            },
            "source": dict(self.source),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1) + "\n"


def _num(value: Any, where: str, *, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProfileError(f"{where}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < lo or v > hi:
        raise ProfileError(f"{where}: {v} is outside the allowed range [{lo}, {hi}]")
    return v


def _mapping(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ProfileError(f"{where}: expected an object, got {type(value).__name__}")
    return value


def _str(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ProfileError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def _tp_key(key: str, where: str) -> int:
    try:
        tp = int(key)
    except (TypeError, ValueError):
        raise ProfileError(f"{where}: TP degree key {key!r} is not an integer") from None
    if tp < 1 or tp > 64 or str(tp) != str(key).strip():
        raise ProfileError(f"{where}: TP degree key {key!r} must be an integer in [1, 64]")
    return tp


def _array(value: Any, where: str, n: int, *, lo: float, hi: float) -> np.ndarray:
    if not isinstance(value, list | tuple):
        raise ProfileError(f"{where}: expected a list of {n} numbers, got {value!r}")
    if len(value) != n:
        raise ProfileError(f"{where}: has {len(value)} values, clocks_mhz has {n}")
    arr = np.array([_num(v, f"{where}[{i}]", lo=lo, hi=hi) for i, v in enumerate(value)])
    arr.setflags(write=False)
    return arr


def profile_from_dict(data: Mapping[str, Any]) -> Profile:
    """Validate a decoded profile document and build a :class:`Profile`."""
    data = _mapping(data, "profile")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ProfileError(f"unknown top-level field(s) {unknown}; allowed: {sorted(_TOP_KEYS)}")
    missing = sorted(k for k in _TOP_KEYS - {"source"} if k not in data)
    if missing:
        raise ProfileError(f"missing field(s) {missing}")
    if data["format"] != FORMAT_NAME:
        raise ProfileError(f"format: expected {FORMAT_NAME!r}, got {data['format']!r}")
    if data["version"] != FORMAT_VERSION:
        raise ProfileError(
            f"version: this coolserve reads version {FORMAT_VERSION}, got {data['version']!r}"
        )
    name = _str(data["name"], "name")
    gpu = _str(data["gpu"], "gpu")
    model = _str(data["model"], "model")

    clocks_raw = data["clocks_mhz"]
    if not isinstance(clocks_raw, list | tuple) or not clocks_raw:
        raise ProfileError(f"clocks_mhz: expected a non-empty list, got {clocks_raw!r}")
    clocks: list[int] = []
    for i, c in enumerate(clocks_raw):
        v = _num(c, f"clocks_mhz[{i}]", lo=100.0, hi=5000.0)
        if v != int(v):
            raise ProfileError(f"clocks_mhz[{i}]: {v} is not a whole number of MHz")
        clocks.append(int(v))
    if any(b <= a for a, b in itertools.pairwise(clocks)):
        raise ProfileError(f"clocks_mhz: must be strictly ascending, got {clocks}")
    n = len(clocks)
    default_clock = _num(data["default_clock_mhz"], "default_clock_mhz", lo=100.0, hi=5000.0)

    bounds_raw = _mapping(data["latency_bound_s"], "latency_bound_s")
    bounds: dict[JobClass, float] = {}
    for key in bounds_raw:
        try:
            JobClass.parse(str(key))
        except ValueError as e:
            raise ProfileError(f"latency_bound_s: {e}") from None
    for c in CLASSES:
        if c.name not in bounds_raw:
            raise ProfileError(f"latency_bound_s.{c.name}: missing")
        bounds[c] = _num(bounds_raw[c.name], f"latency_bound_s.{c.name}", lo=1e-3, hi=3600.0)

    dvfs_raw = _mapping(data["dvfs"], "dvfs")
    dvfs: dict[int, dict[JobClass, DvfsTable]] = {}
    for tp_key, rows_raw in dvfs_raw.items():
        tp = _tp_key(tp_key, "dvfs")
        rows_raw = _mapping(rows_raw, f"dvfs.{tp_key}")
        rows: dict[JobClass, DvfsTable] = {}
        for cls_key in rows_raw:
            try:
                JobClass.parse(str(cls_key))
            except ValueError as e:
                raise ProfileError(f"dvfs.{tp_key}: {e}") from None
        for c in CLASSES:
            where = f"dvfs.{tp_key}.{c.name}"
            if c.name not in rows_raw:
                raise ProfileError(f"{where}: missing")
            t = _mapping(rows_raw[c.name], where)
            extra = sorted(set(t) - set(_DVFS_KEYS))
            if extra:
                raise ProfileError(f"{where}: unknown field(s) {extra}")
            for k in _DVFS_KEYS:
                if k not in t:
                    raise ProfileError(f"{where}.{k}: missing")
            rows[c] = DvfsTable(
                latency_s=_array(t["latency_s"], f"{where}.latency_s", n, lo=1e-4, hi=3600.0),
                power_w=_array(t["power_w"], f"{where}.power_w", n, lo=0.0, hi=2000.0),
                temp_c=_array(t["temp_c"], f"{where}.temp_c", n, lo=-20.0, hi=150.0),
            )
        dvfs[tp] = rows

    pools_raw = _mapping(data["pools"], "pools")
    pools: dict[int, PoolProfile] = {}
    for tp_key, p_raw in pools_raw.items():
        tp = _tp_key(tp_key, "pools")
        where = f"pools.{tp_key}"
        p = _mapping(p_raw, where)
        extra = sorted(set(p) - set(_POOL_KEYS))
        if extra:
            raise ProfileError(f"{where}: unknown field(s) {extra}")
        for k in _POOL_KEYS:
            if k not in p:
                raise ProfileError(f"{where}.{k}: missing")
        pool = PoolProfile(
            tp=tp,
            capacity_tokens_per_s=_num(
                p["capacity_tokens_per_s"], f"{where}.capacity_tokens_per_s", lo=1e-6, hi=1e9
            ),
            busy_power_w=_num(p["busy_power_w"], f"{where}.busy_power_w", lo=0.0, hi=1e5),
            idle_power_w=_num(p["idle_power_w"], f"{where}.idle_power_w", lo=0.0, hi=1e5),
            temp_c=_num(p["temp_c"], f"{where}.temp_c", lo=-20.0, hi=150.0),
            reference_clock_mhz=_num(
                p["reference_clock_mhz"], f"{where}.reference_clock_mhz", lo=100.0, hi=5000.0
            ),
        )
        if pool.idle_power_w > pool.busy_power_w:
            raise ProfileError(
                f"{where}: idle_power_w ({pool.idle_power_w}) exceeds busy_power_w "
                f"({pool.busy_power_w})"
            )
        pools[tp] = pool
    if not pools:
        raise ProfileError("pools: at least one TP degree is required")
    if set(pools) != set(dvfs):
        raise ProfileError(
            f"dvfs and pools must cover the same TP degrees: dvfs {sorted(dvfs)}, "
            f"pools {sorted(pools)}"
        )

    source_raw = _mapping(data.get("source", {}), "source")
    source = {str(k): str(v) for k, v in source_raw.items()}
    return Profile(
        name=name,
        gpu=gpu,
        model=model,
        clocks_mhz=tuple(clocks),
        default_clock_mhz=round(default_clock),
        latency_bound_s=bounds,
        dvfs=dvfs,
        pools=pools,
        source=source,
    )


def load_profile(path: str | os.PathLike[str]) -> Profile:
    """Read and validate a profile JSON file; raises :class:`ProfileError` naming the field."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ProfileError(f"cannot read profile {p}: {e.strerror}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ProfileError(f"profile {p} is not valid JSON: {e}") from None
    try:
        return profile_from_dict(data)
    except ProfileError as e:
        raise ProfileError(f"profile {p}: {e}") from None


def profile_for_config(cfg: Any) -> Profile:
    """The profile ``dvfs.profile_path`` names (None: the shipped one); a file that cannot be
    read or validated, or that lacks a degree of ``tp.modes``, is a
    :class:`daemon.config.ConfigError` naming the key."""
    from daemon.config import ConfigError

    path = cfg.dvfs.profile_path
    if not path:
        prof = load_default_profile()
    else:
        try:
            prof = load_profile(path)
        except ProfileError as e:
            raise ConfigError(f"dvfs.profile_path: {e}") from None
    missing = sorted(set(cfg.tp.modes) - set(prof.tps))
    if missing:  # every layer reads a degree's capacity and power from the profile
        raise ConfigError(
            f"tp.modes {list(cfg.tp.modes)}: the profile ({path or 'shipped'}) has no pool for "
            f"TP {', '.join(map(str, missing))}; its degrees: {sorted(prof.tps)}"
        )
    return prof


def load_default_profile() -> Profile:
    """The shipped V100-SXM2-16GB / Llama-2-7B profile (``daemon/profiles/v100_llama2_7b.json``)."""
    return load_profile(DEFAULT_PROFILE_PATH)
