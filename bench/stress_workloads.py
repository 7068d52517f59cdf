"""coolserve against baseline on workloads unlike the default day (a burst, an idle stretch,
only short or only long prompts) and on the shipped one-server config.

Each scenario is a synthetic trace (Azure CSV format, made here with a fixed seed: Poisson
arrivals; context tokens lognormal(6.8, 1.0) capped at 7,400, generated lognormal(4.5, 1.0)
capped at 2,000, unless the scenario says otherwise), replayed by ``coolserve simulate --trace``
in a subprocess:

* ``burst``: 5 req/s for 1 h, plus 20,000 requests in 10 s at 00:30;
* ``idle``: 3 requests at 00:00, nothing for 6 h, then 40 req/s for 1.5 h;
* ``short``: 40 req/s for 1 h, context 10-200, generated 5-90 tokens;
* ``long``: 10 req/s for 1 h, context 4,000-7,400, generated 20-600 tokens;
* ``one_server``: the default synthetic day's first 3 h on ``deploy/coolserve.yaml`` (one
  8-GPU server, simulated adapters);
* ``one_server_ramp``: ``deploy/coolserve.yaml`` with a prior of 1,000 tokens/s, 0.5 req/s for
  1 h, then 5 req/s for 3 h (the lone server must switch up from a small pool);
* ``one_server_overload``: the same with 10 req/s, more than even TP8 serves.

Last line of stdout with ``--json``: one JSON object, a key per scenario, each ``{policy:
{"compute_energy_wh", "latency_p50_s", "latency_p99_s", "slo_attainment",
"dropped_requests"}}`` for baseline and coolserve, plus ``wall_s``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = (
    "burst", "idle", "short", "long", "one_server", "one_server_ramp", "one_server_overload"
)  # fmt: skip
KEYS = ("compute_energy_wh", "latency_p50_s", "latency_p99_s", "slo_attainment", "dropped_requests")


def _write(path: Path, t_s, ctx, gen) -> None:
    base = dt.datetime(2024, 3, 5)
    o = np.argsort(t_s, kind="stable")
    with path.open("w") as f:
        f.write("TIMESTAMP,ContextTokens,GeneratedTokens\n")
        for t, c, g in zip(np.asarray(t_s)[o], np.asarray(ctx)[o], np.asarray(gen)[o], strict=True):
            ts = base + dt.timedelta(seconds=float(t))
            f.write(f"{ts:%Y-%m-%d %H:%M:%S}.{ts.microsecond * 10:07d},{int(c)},{int(g)}\n")


def _traffic(rng, t0: float, dur_s: float, rate: float):
    n = rng.poisson(rate * dur_s)
    t = t0 + np.sort(rng.random(n)) * dur_s
    ctx = np.clip(rng.lognormal(6.8, 1.0, n), 1, 7400).astype(int)
    gen = np.clip(rng.lognormal(4.5, 1.0, n), 1, 2000).astype(int)
    return t, ctx, gen


def make_trace(name: str, path: Path) -> float:
    """Write scenario ``name``'s trace; returns the hours to replay."""
    rng = np.random.default_rng(1)
    if name == "burst":
        t, c, g = _traffic(rng, 0.0, 3600.0, 5.0)
        tb, cb, gb = _traffic(rng, 1800.0, 10.0, 2000.0)
        _write(path, np.r_[t, tb], np.r_[c, cb], np.r_[g, gb])
        return 1.0
    if name == "idle":
        t, c, g = _traffic(rng, 6 * 3600.0, 5400.0, 40.0)
        _write(path, np.r_[[0.0, 1.0, 2.0], t], np.r_[[500] * 3, c], np.r_[[50] * 3, g])
        return 7.5
    if name.startswith("one_server_"):
        t, c, g = _traffic(rng, 0.0, 3600.0, 0.5)
        t2, c2, g2 = _traffic(rng, 3600.0, 3 * 3600.0, 5.0 if name.endswith("ramp") else 10.0)
        _write(path, np.r_[t, t2], np.r_[c, c2], np.r_[g, g2])
        return 4.0
    n = rng.poisson((40 if name == "short" else 10) * 3600)
    t = np.sort(rng.random(n)) * 3600.0
    if name == "short":
        _write(path, t, rng.integers(10, 200, n), rng.integers(5, 90, n))
    else:
        _write(path, t, rng.integers(4000, 7400, n), rng.integers(20, 600, n))
    return 1.0


def run(name: str, tmp: Path) -> dict[str, object]:
    cmd = [sys.executable, "-m", "daemon"]
    if name == "one_server":
        # simulate runs on simulated adapters whatever the file's adapter keys say
        cmd += ["--config", str(ROOT / "deploy" / "coolserve.yaml"), "simulate", "--hours", "3"]
    else:
        trace = tmp / f"{name}.csv"
        hours = make_trace(name, trace)
        if name.startswith("one_server_"):
            cmd += ["--config", str(ROOT / "deploy" / "coolserve.yaml")]
        cmd += ["simulate", "--trace", str(trace), "--hours", f"{hours:g}"]
    cmd += ["--policies", "baseline,coolserve", "--json", "--quiet", "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if name.startswith("one_server_"):
        env["COOLSERVE__FORECASTER__PRIOR_TOKENS_PER_S"] = "1000"
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    return {pol: {k: out[pol][k] for k in KEYS} for pol in ("baseline", "coolserve")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    bad = [s for s in args.scenarios if s not in SCENARIOS]
    if bad:
        ap.error(f"--scenarios: unknown {', '.join(bad)}; choose from {', '.join(SCENARIOS)}")
    t0 = time.monotonic()
    out: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as d:
        for name in args.scenarios:
            out[name] = run(name, Path(d))
            if not args.json:
                print(name, json.dumps(out[name]), flush=True)
    out["wall_s"] = time.monotonic() - t0
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
