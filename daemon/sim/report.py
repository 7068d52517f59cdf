"""The dry run's report: a self-contained HTML page, its PNG figures and a CSV time series.

Figures follow the paper: Fig. 3's panels over the day for every policy (utilization, the
workload served, active servers, mean GPU clock, compute power, return and inlet temperature,
supply temperature, airflow, and cooling power), Fig. 4's one-hour zooms around the steepest
rise and fall of the load, Table V (the TP schedule over 5-minute windows), Table VI (the
comparison, for every policy) and the appendix's spatial exhaust temperature across servers.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from daemon.config import CoolserveConfig
from daemon.profile import Profile
from daemon.sim.run import PolicyResult

PANELS: list[tuple[str, str, str]] = [
    ("utilization", "GPU busy fraction U of the serving pools (the power model's input)", "%"),
    ("tokens_per_s", "Workload served (tokens/s)", "k tokens/s"),
    ("active_servers", "Active servers", "servers"),
    ("mean_busy_clock_mhz", "Mean GPU clock (pool GPUs)", "MHz"),
    ("compute_power_w", "Compute power", "kW"),
    ("return_c", "Return-air temperature", "°C"),
    ("inlet_c", "Inlet (cold-aisle) temperature", "°C"),
    ("supply_c", "RCU supply temperature", "°C"),
    ("airflow_m3s", "RCU airflow", "m³/s"),
    ("cooling_power_w", "Cooling power (source + fans)", "kW"),
]
COLORS = {
    "baseline": "#d62728",
    "coolserve": "#1f77b4",
    "oracle": "#2ca02c",
    "best-static": "#9467bd",
    "dvfs-only": "#ff7f0e",
    "tp-only": "#8c564b",
    "mpc-only": "#e377c2",
    "coolserve-pid": "#17becf",
}


def _series(r: PolicyResult, key: str) -> np.ndarray:
    scale = {"compute_power_w": 1e-3, "cooling_power_w": 1e-3, "tokens_per_s": 1e-3}.get(key, 1.0)
    if key == "utilization":
        scale = 100.0
    return np.array([getattr(s, key) for s in r.samples], dtype=float) * scale


def _t_h(r: PolicyResult) -> np.ndarray:
    return np.array([s.t_s for s in r.samples]) / 3600.0


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def _fig_panels(
    results: Sequence[PolicyResult], t_range_h: tuple[float, float] | None, title: str
) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(5, 2, figsize=(12, 13.5), sharex=True)
    for ax, (key, name, unit) in zip(axes.flat, PANELS, strict=True):
        for r in results:
            t = _t_h(r)
            y = _series(r, key)
            if t_range_h is not None:
                m = (t >= t_range_h[0]) & (t <= t_range_h[1])
                t, y = t[m], y[m]
            ax.plot(t, y, lw=1.0, label=r.policy, color=COLORS.get(r.policy))
        ax.set_title(name, fontsize=10)
        ax.set_ylabel(unit, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (h)")
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    data = _png(fig)
    plt.close(fig)
    return data


def _fig_exhaust(results: Sequence[PolicyResult], limit_c: float | None) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    width = 0.8 / max(1, len(results))
    for k, r in enumerate(results):
        ex = np.asarray(r.exhaust_mean_c)
        if ex.size == 0:
            continue
        x = np.arange(ex.size) + k * width
        ax.bar(x, ex, width=width, label=r.policy, color=COLORS.get(r.policy))
    ax.set_xlabel("server (0 = nearest the RCU)")
    ax.set_ylabel("mean exhaust temperature (°C)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    ax.set_title("Spatial exhaust temperature across the rack (day mean)")
    fig.tight_layout()
    data = _png(fig)
    plt.close(fig)
    return data


def _transitions(r: PolicyResult) -> tuple[float, float]:
    """Centres (h) of the steepest one-hour rise and fall of the utilisation."""
    t = _t_h(r)
    comp = _series(r, "compute_power_w")
    if t.size < 4:
        return 0.5, 0.5
    step_h = float(np.median(np.diff(t))) or 1 / 120
    w = max(1, min(round(1.0 / step_h), t.size - 1))
    d = comp[w:] - comp[:-w]
    rise = float(t[int(np.argmax(d)) + w // 2])
    fall = float(t[int(np.argmin(d)) + w // 2])
    return rise, fall


_SAVING_COLUMNS = {
    "compute_energy_pct": "Compute saving %",
    "cooling_energy_pct": "Cooling saving %",
    "mean_gpu_temp_pct": "Mean GPU temp lower %",
    "latency_p50_change_pct": "p50 latency change %",
}


def _savings_table(savings: dict[str, Any]) -> str:
    """Per-policy savings against one reference (baseline or best-static); "" when none."""
    rows = [
        [n, *[v.get(k) for k in _SAVING_COLUMNS]] for n, v in savings.items() if isinstance(v, dict)
    ]
    return _table(["Policy", *_SAVING_COLUMNS.values()], rows) if rows else ""


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    h = "".join(f"<th>{html.escape(str(x))}</th>" for x in headers)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(x))}</td>" for x in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        if not math.isfinite(x):
            return "–"
        return f"{x:.4g}" if abs(x) < 1e5 else f"{x:,.0f}"
    return str(x)


def _img(name: str, data: bytes, alt: str) -> str:
    b64 = base64.b64encode(data).decode()
    return (
        f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'
        f"<figcaption>{html.escape(alt)} ({html.escape(name)})</figcaption></figure>"
    )


def write_csv(path: str, results: Sequence[PolicyResult]) -> None:
    keys = (
        [k for k in results[0].samples[0].__dataclass_fields__ if k != "exhaust_c"]
        if results and results[0].samples
        else []
    )
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        n_srv = len(results[0].samples[0].exhaust_c) if keys else 0
        w.writerow(["policy", *keys, *[f"exhaust_c_{i}" for i in range(n_srv)]])
        for r in results:
            for s in r.samples:
                w.writerow([r.policy, *[getattr(s, k) for k in keys], *s.exhaust_c])


def _wall_time(summary: dict[str, Any]) -> str:
    """The report's wall-time sentence: seconds until the report was written (the JSON's
    ``wall_s_simulation``; its ``wall_s`` also counts writing this report)."""
    sim = _fmt(summary.get("wall_s_simulation", 0.0))
    return (
        f"Wall time to this report: {sim} s (JSON <code>wall_s_simulation</code>; "
        "<code>wall_s</code> adds writing the report)."
    )


def write_report(
    out_dir: str,
    cfg: CoolserveConfig,
    results: Sequence[PolicyResult],
    summary: dict[str, Any],
    profile: Profile,
) -> str:
    """Write report.html, fig_*.png and timeseries.csv into ``out_dir``; returns the HTML path."""
    os.makedirs(out_dir, exist_ok=True)
    results = list(results)
    pngs: dict[str, bytes] = {}
    pngs["fig3_day.png"] = _fig_panels(results, None, "Fig. 3 — the simulated day")
    focus = next((r for r in results if r.policy == "coolserve"), results[0])
    rise, fall = _transitions(focus)
    pngs["fig4_rise.png"] = _fig_panels(
        results,
        (rise - 0.5, rise + 0.5),
        f"Fig. 4 (left) — one hour around the rise at {rise:.1f} h",
    )
    pngs["fig4_fall.png"] = _fig_panels(
        results,
        (fall - 0.5, fall + 0.5),
        f"Fig. 4 (right) — one hour around the fall at {fall:.1f} h",
    )
    pngs["fig_exhaust.png"] = _fig_exhaust(results, cfg.limits.cold_max_c)
    for name, data in pngs.items():
        with open(os.path.join(out_dir, name), "wb") as fh:
            fh.write(data)
    write_csv(os.path.join(out_dir, "timeseries.csv"), results)

    # Table VI for every policy
    metric_rows = [
        ("Computing energy (Wh/GPU)", "compute_energy_wh_per_gpu"),
        ("Cooling energy (Wh/GPU)", "cooling_energy_wh_per_gpu"),
        ("Mean GPU temperature (°C)", "mean_gpu_temp_c"),
        ("Max GPU temperature (°C)", "max_gpu_temp_c"),
        ("Latency p50 (s)", "latency_p50_s"),
        ("Latency p99 (s)", "latency_p99_s"),
        ("Latency p50, short prompts (s)", "latency_p50_short_prompt_s"),
        ("Latency p50, long prompts (s)", "latency_p50_long_prompt_s"),
        ("SLO attainment", "slo_attainment"),
        ("Thermal violations (samples)", "thermal_violations"),
        ("Requests", "requests"),
        ("Dropped requests", "dropped_requests"),
    ]
    pol = summary["policies"]
    names = list(pol)
    t6 = _table(
        ["Metric", *names], [[label, *[pol[n].get(k) for n in names]] for label, k in metric_rows]
    )
    t6b = _savings_table(summary.get("savings_vs_baseline", {}))
    t6c = _savings_table(summary.get("savings_vs_best_static", {}))
    # Table V: TP schedule (coolserve, 12 windows around the biggest change, plus counts)
    sched = focus.tp_schedule
    modes = list(cfg.tp.modes)
    t5 = "<p>No TP windows were decided by this policy.</p>"
    if sched:
        k = max(
            range(len(sched)),
            key=lambda i: sum(
                abs(sched[i].get(f"tp{m}", 0) - sched[max(0, i - 1)].get(f"tp{m}", 0))
                for m in modes
            ),
        )
        lo = max(0, min(k - 6, len(sched) - 12))
        window = sched[lo : lo + 12]
        t5 = _table(
            ["TP mode", *[f"W{i + 1} ({s['t_s'] / 3600:.2f} h)" for i, s in enumerate(window)]],
            [[f"TP{m}", *[s.get(f"tp{m}", 0) for s in window]] for m in modes],
        )
    extra = []
    for key in (
        "oracle_share_of_saving",
        "mpc_vs_pid_cooling_energy_pct",
        "mpc_vs_pid_under_hierarchy_pct",
    ):
        if key in summary:
            extra.append(f"<li><b>{key}</b>: {_fmt(summary[key])}</li>")
    defs = summary.get("policy_definitions", {})
    def_rows = [[n, str(d)] for n, d in defs.items()]  # _table escapes
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>coolserve dry run</title>",
        "<style>body{font-family:sans-serif;max-width:1150px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
        "padding:4px 8px;text-align:right}th{background:#eee}td:first-child{text-align:left}"
        "img{max-width:100%}figcaption{font-size:.85em;color:#555}</style></head><body>",
        "<h1>coolserve dry run</h1>",
        f"<p>Workload: {html.escape(str(summary.get('workload', {})))}. Rack: "
        f"{cfg.plant.rack.n_servers} servers × {cfg.plant.rack.gpus_per_server} GPUs. "
        f"Profile: {html.escape(profile.name)}. {_wall_time(summary)}</p>",
        "<h2>Table VI — comparison</h2>",
        t6,
        "<h3>Savings vs baseline</h3>",
        t6b,
        "<h3>Savings vs best-static</h3>" if t6c else "",
        t6c,
        f"<ul>{''.join(extra)}</ul>" if extra else "",
        "<h2>Fig. 3 — the day</h2>",
        _img(
            "fig3_day.png",
            pngs["fig3_day.png"],
            "Day panels, every policy (PID for baseline, MPC for coolserve)",
        ),
        "<h2>Fig. 4 — one-hour zooms</h2>",
        _img("fig4_rise.png", pngs["fig4_rise.png"], "Low to high traffic"),
        _img("fig4_fall.png", pngs["fig4_fall.png"], "High to low traffic"),
        f"<h2>Table V — TP schedule ({html.escape(focus.policy)})</h2>",
        t5,
        "<h2>Spatial exhaust temperature</h2>",
        _img("fig_exhaust.png", pngs["fig_exhaust.png"], "Mean exhaust per server"),
        "<h2>Policies</h2>",
        _table(["Policy", "Definition"], def_rows),
        "<p>Time series: <a href='timeseries.csv'>timeseries.csv</a>. Decision logs: "
        "decisions-&lt;policy&gt;.jsonl.</p>",
        "</body></html>",
    ]
    path = os.path.join(out_dir, "report.html")
    with open(path, "w") as fh:
        fh.write("\n".join(parts))
    return path
