"""The runtime forecaster after a long idle period, with and without the plausibility guard.

ServeGen m-small (10-min steps; reads ../shared/data, nothing copied). At each resume point
(every 12 h over days 2-10, inside the shipped model's training range) the ``--idle-h`` hours
before it are replaced by zero-token windows; the runtime ``Forecaster`` is fed the 10-min
observations from 36 h before the resume point and asked, over the 12 h after it, for the next
30 min at every 30-min boundary (from 30 min after the resume: at the resume itself the last
step is the idle one) and for the next 5 min at every 10-min boundary (target: half the 10-min
step). Guarded (the defaults of ``forecaster.max_window_dip`` and ``max_step_ratio``) and
unguarded (both None) runs score the same windows. Last line of stdout with ``--json``: one
JSON object, keys ``idle_<h>h`` each ``{"guarded": {"mape_pct", "nrmse_pct"},
"unguarded": {...}, "guarded_5min": {...}, "unguarded_5min": {...}, "refused_pct",
"n_windows"}``.

Also (``--troughs``): racks whose nightly trough lies far below the day, on synthetic days (log
sinusoid with the given peak-to-trough factor, 15 % log-normal noise, seed 0; two days of
warm-up, three scored at every 30-min boundary): keys ``trough_<f>x`` with ``guarded``,
``unguarded``, ``persistence`` ({"mape_pct", "nrmse_pct"}) and ``refused_pct``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.config import ForecasterConfig
from daemon.forecast.forecaster import Forecaster
from daemon.forecast.metrics import score
from daemon.forecast.series import load_series

CSV = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "servegen"
CSV = CSV / "servegen_language_10min.csv"
STEP_S = 600.0
DAY = 144  # 10-min steps
UNGUARDED = ForecasterConfig(max_step_ratio=None, max_window_dip=None)  # both checks off


def _scenario(s, resume: int, idle_steps: int, cfg: ForecasterConfig):
    """(30-min forecasts, targets, sources), (5-min forecasts, targets) for one resume point."""
    fc = Forecaster.from_config(cfg)
    tot = s.context_tokens + s.generated_tokens
    f30, y30, src, f5, y5 = [], [], [], [], []
    for i in range(resume - 36 * 6, resume + 12 * 6):
        t = i * STEP_S
        if i > resume and (i - resume) % 3 == 0 and not s.gap[i : i + 3].any():
            f = fc.forecast_tokens(1800.0, t)
            f30.append(f.total_tokens), y30.append(tot[i : i + 3].sum()), src.append(f.source)
        if i > resume and not s.gap[i]:
            f5.append(fc.forecast_tokens(300.0, t).total_tokens), y5.append(tot[i] / 2)
        if resume - idle_steps <= i < resume:
            fc.observe(t, 0.0, 0.0, STEP_S)
        elif not s.gap[i]:
            fc.observe(t, s.context_tokens[i], s.generated_tokens[i], STEP_S)
    return (f30, y30, src), (f5, y5)


def run(idle_hours: list[float], model_name: str) -> dict[str, object]:
    s = load_series(CSV, STEP_S, model_name)
    resumes = list(range(2 * DAY, 10 * DAY + 1, DAY // 2))
    out: dict[str, object] = {"resume_points": len(resumes)}
    for h in idle_hours:
        row: dict[str, object] = {}
        for name, cfg in (("guarded", ForecasterConfig()), ("unguarded", UNGUARDED)):
            p30, y30, p5, y5, src = [], [], [], [], []
            for r in resumes:
                (a, b, c), (d, e) = _scenario(s, r, round(h * 6), cfg)
                p30 += a
                y30 += b
                src += c
                p5 += d
                y5 += e
            m30, m5 = np.ones(len(y30), bool), np.ones(len(y5), bool)
            row[name] = score(np.array(y30), np.array(p30), m30)
            row[f"{name}_5min"] = score(np.array(y5), np.array(p5), m5)
            if name == "guarded":
                row["refused_pct"] = 100.0 * float(np.mean([x != "lstm" for x in src]))
                row["n_windows"] = len(y30)
        out[f"idle_{h:g}h"] = row
    return out


def troughs(factors: list[float]) -> dict[str, object]:
    """Guarded vs unguarded 30-min forecasts on synthetic diurnal days of deepening troughs."""
    out: dict[str, object] = {}
    rng = np.random.default_rng(0)
    n = 5 * DAY
    k = np.arange(n)
    for f in factors:
        amp = np.log(f) / 2
        level = 1e8 * np.exp(amp * np.sin(2 * np.pi * k / DAY) + 0.15 * rng.standard_normal(n))
        row: dict[str, object] = {}
        for name, cfg in (("guarded", ForecasterConfig()), ("unguarded", UNGUARDED)):
            fc = Forecaster.from_config(cfg)
            p, y, q, src = [], [], [], []
            for i in range(n - 3):
                if i >= 2 * DAY and i % 3 == 0:
                    fcast = fc.forecast_tokens(1800.0, i * STEP_S)
                    p.append(fcast.total_tokens), src.append(fcast.source)
                    y.append(level[i : i + 3].sum()), q.append(level[i - 3 : i].sum())
                fc.observe(i * STEP_S, 0.8 * level[i], 0.2 * level[i], STEP_S)
            mask = np.ones(len(y), bool)
            row[name] = score(np.array(y), np.array(p), mask)
            if name == "guarded":
                row["persistence"] = score(np.array(y), np.array(q), mask)
                row["refused_pct"] = 100.0 * float(np.mean([x != "lstm" for x in src]))
        out[f"trough_{f:g}x"] = row
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--idle-h", type=float, nargs="+", default=[0.0, 2.0, 4.0, 8.0])
    ap.add_argument("--troughs", type=float, nargs="*", default=[4.0, 10.0, 20.0, 100.0])
    ap.add_argument("--model-name", default="m-small")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if any(not 0 <= h <= 24 for h in args.idle_h):
        ap.error("--idle-h: each value must be within 0-24 hours")
    if any(not 1 <= f <= 1e6 for f in args.troughs):
        ap.error("--troughs: each factor must be within 1-1e6")
    if not CSV.exists():
        print(json.dumps({"skipped": f"{CSV} not found"}))
        return 0
    t0 = time.monotonic()
    out = {**run(args.idle_h, args.model_name), **troughs(args.troughs)}
    out["wall_s"] = time.monotonic() - t0
    if not args.json:
        for k, v in out.items():
            if isinstance(v, dict) and k.startswith("trough_"):
                g, u, q = v["guarded"], v["unguarded"], v["persistence"]
                print(
                    f"{k}: 30 min MAPE guarded {g['mape_pct']:.2f}, unguarded "
                    f"{u['mape_pct']:.2f}, persistence {q['mape_pct']:.2f} %; "
                    f"refused {v['refused_pct']:.1f} %"
                )
            elif isinstance(v, dict):
                g, u = v["guarded"], v["unguarded"]
                print(
                    f"{k}: 30 min guarded {g['mape_pct']:.2f} / {g['nrmse_pct']:.2f}, unguarded "
                    f"{u['mape_pct']:.2f} / {u['nrmse_pct']:.2f} MAPE / nRMSE %; "
                    f"refused {v['refused_pct']:.1f} % of {v['n_windows']} windows"
                )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
