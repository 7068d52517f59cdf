"""Build the shipped profile ``v100_llama2_7b.json`` from the paper's tables and fitted models.

    python -m daemon.profiles.build_v100            # rewrite the JSON
    python -m daemon.profiles.build_v100 --check    # exit 1 if the JSON differs from a rebuild

Where each number comes from (details in docs/gpu-and-serving-model.md):

* TP2 DVFS rows: the paper's Table II verbatim; its 3047 / 2373 / 935-token workloads stand for
  the classes L / M / S.
* TP4 / TP8 DVFS rows (derived): latency = Table II x the serving model's latency ratio
  TP_m / TP2 for the same job at the same (applied) clock; power per GPU = Table II x Table I's
  mean per-GPU power ratio TP_m / TP2; temperature = Table II + R * (power difference), R the
  GPU thermal resistance of the plant.
* Pools: capacity from the serving model at the default clock for the reference token mix; busy
  and idle power = TP x P_GPU(f, U=1 / U=0) of the fitted power model; temperature = the GPU
  thermal model's steady state at busy power and a reference cold aisle.
* Latency bounds: SLO choices (the paper states none), see ``LATENCY_BOUND_S``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from daemon.job_classes import CLASSES, JobClass
from daemon.profile import DEFAULT_PROFILE_PATH, FORMAT_NAME, FORMAT_VERSION, profile_from_dict
from simplant.gpu_power import gpu_power_w
from simplant.paper_tables import PAPER_CLOCKS_MHZ, TABLE_I, TABLE_II, TP_DEGREES
from simplant.params import GpuPowerParams, GpuThermalParams, ServingParams
from simplant.serving_model import ServingModel

DEFAULT_CLOCK_MHZ = 1312  # V100-SXM2 default application clock (baseline policy)
# End-to-end SLO per class: what the operator's static deployment (10 TP8 pools at the default
# clock, Algorithm 1) delivers at its design peak (60 % of nominal saturation throughput, the
# dry run's default peak): per-class p99.5 measured in PoolBank on the Azure 2023 mix, 1 h flat
# load, seeds 1 / 2: S 50.4 / 15.0 s, M 54.0 / 21.2 s, L 70.9 / 42.8 s; bounds set between
# the two. eq. 10's per-job bound is the tighter slowdown tolerance (dvfs.max_slowdown_frac).
LATENCY_BOUND_S = {JobClass.S: 30.0, JobClass.M: 40.0, JobClass.L: 60.0}
REFERENCE_COLD_C = 22.0  # cold-aisle temperature for pool temperatures (plant reference point)


def _round(x: np.ndarray | float, nd: int = 4) -> Any:
    if isinstance(x, np.ndarray):
        return [round(float(v), nd) for v in x]
    return round(float(x), nd)


def build_profile(
    serving: ServingParams | None = None,
    power: GpuPowerParams | None = None,
    thermal: GpuThermalParams | None = None,
) -> dict[str, Any]:
    """The profile document (a dict ready for JSON)."""
    sp = serving or ServingParams()
    pp = power or GpuPowerParams()
    tp_ = thermal or GpuThermalParams()
    model = ServingModel(sp)
    clocks = np.asarray(PAPER_CLOCKS_MHZ, dtype=float)
    assert np.array_equal(clocks, TABLE_II.clocks_mhz)
    gen = sp.calib_gen_tokens
    # Table I per-GPU power ratio TP_m / TP2, mean over its rows.
    per_gpu = TABLE_I.gpu_power_w
    power_ratio = {
        tp: float(np.mean(per_gpu[:, k] / per_gpu[:, 0])) for k, tp in enumerate(TP_DEGREES)
    }

    dvfs: dict[str, dict[str, dict[str, list[float]]]] = {}
    for tp in TP_DEGREES:
        rows: dict[str, dict[str, list[float]]] = {}
        for cls in CLASSES:
            j = TABLE_II.column(cls)
            lat2 = TABLE_II.latency_s[:, j]
            pw2 = TABLE_II.gpu_power_w[:, j]
            t2 = TABLE_II.temp_c[:, j]
            if tp == TABLE_II.tp:
                lat, pw, temp = lat2, pw2, t2
            else:
                ctx = TABLE_II.total_tokens[j] - gen
                ratio = np.array(
                    [
                        model.request_latency_s(tp, f, ctx, gen)
                        / model.request_latency_s(2, f, ctx, gen)
                        for f in clocks
                    ]
                )
                lat = lat2 * ratio
                pw = pw2 * power_ratio[tp]
                temp = t2 + tp_.resistance_k_per_w * (pw - pw2)
            rows[cls.name] = {
                "latency_s": _round(lat),
                "power_w": _round(pw, 2),
                "temp_c": _round(temp, 2),
            }
        dvfs[str(tp)] = rows

    pools: dict[str, dict[str, float]] = {}
    f_ref = float(DEFAULT_CLOCK_MHZ)
    for tp in TP_DEGREES:
        # Rounded per GPU first, so pool powers are exact multiples (TP8 = 2 x TP4 ties stay ties).
        busy_gpu_w = round(float(gpu_power_w(f_ref, 1.0, pp)), 3)
        idle_gpu_w = round(float(gpu_power_w(f_ref, 0.0, pp)), 3)
        pools[str(tp)] = {
            "capacity_tokens_per_s": _round(
                model.capacity_tokens_per_s(tp, f_ref, sp.ref_ctx_tokens, sp.ref_gen_tokens), 1
            ),
            "busy_power_w": tp * busy_gpu_w,
            "idle_power_w": tp * idle_gpu_w,
            "temp_c": _round(
                REFERENCE_COLD_C + tp_.resistance_k_per_w * busy_gpu_w + tp_.offset_k, 2
            ),
            "reference_clock_mhz": f_ref,
        }

    source = {
        "dvfs.2": "paper Table II verbatim (TP2; 3047/2373/935 tokens -> L/M/S); power per GPU",
        "dvfs.4,dvfs.8 latency_s": (
            "derived: Table II x serving-model latency ratio TP_m/TP2 for the job "
            f"(tokens-{gen} context, {gen} generated, batch 1) "
            f"at min(f, {sp.hw_max_clock_mhz:g}) MHz"
        ),
        "dvfs.4,dvfs.8 power_w": (
            "derived: Table II x Table I mean per-GPU power ratio TP_m/TP2 "
            + ", ".join(f"TP{tp} {power_ratio[tp]:.4f}" for tp in TP_DEGREES)
        ),
        "dvfs.4,dvfs.8 temp_c": (
            f"derived: Table II + R*(power - Table II power), R = {tp_.resistance_k_per_w} K/W"
        ),
        "pools.capacity_tokens_per_s": (
            "simplant.serving_model capacity (context+generated tokens/s at saturation) at "
            f"{DEFAULT_CLOCK_MHZ} MHz for the Azure 2023 conv+code mean request "
            f"({sp.ref_ctx_tokens:g} context, {sp.ref_gen_tokens:g} generated tokens)"
        ),
        "pools.busy_power_w,idle_power_w": (
            f"per pool: TP x P_GPU({DEFAULT_CLOCK_MHZ} MHz, U=1 / U=0), P_GPU fitted to Tables I-II"
        ),
        "pools.temp_c": (
            f"GPU thermal model steady state {REFERENCE_COLD_C} C + R*P_busy + {tp_.offset_k} K"
        ),
        "latency_bound_s": (
            "SLO choice (the paper gives none): per-class p99.5 of the static 10xTP8 rack at "
            "its design peak (60% of saturation, default clock), see build_v100.py"
        ),
        "default_clock_mhz": "V100-SXM2-16GB default application clock",
        "clocks_mhz": (
            "the paper's DVFS set F; 1600/1800 exceed the V100's 1530 MHz (mapped at run time)"
        ),
        "built_by": "python -m daemon.profiles.build_v100",
    }
    doc = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": "v100-sxm2-16gb/llama-2-7b",
        "gpu": "Tesla V100-SXM2-16GB",
        "model": "meta-llama/Llama-2-7b-hf (fp16)",
        "clocks_mhz": [int(c) for c in clocks],
        "default_clock_mhz": DEFAULT_CLOCK_MHZ,
        "latency_bound_s": {c.name: LATENCY_BOUND_S[c] for c in CLASSES},
        "dvfs": dvfs,
        "pools": pools,
        "source": source,
    }
    profile_from_dict(doc)  # validate
    return doc


def render(doc: dict[str, Any]) -> str:
    return profile_from_dict(doc).to_json()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_PROFILE_PATH)
    ap.add_argument(
        "--check", action="store_true", help="exit 1 if the file differs from a rebuild"
    )
    args = ap.parse_args(argv)
    text = render(build_profile())
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is stale; rebuild with python -m daemon.profiles.build_v100")
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
