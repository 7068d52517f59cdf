"""Physical parameters of the simulated rack, with units in every name.

Defaults are the self-consistent 10 x 8-GPU rack of ``docs/plant.md`` (sources there).
Every value is configurable through the ``plant`` section of the coolserve config.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    # NaN and inf are refused everywhere (an unbounded float field would take them silently)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class AirParams(_Strict):
    density_kg_m3: float = Field(1.18, gt=0.5, le=2.0)
    heat_capacity_j_kgk: float = Field(1006.0, gt=500.0, le=2000.0)

    @property
    def rho_cp_j_m3k(self) -> float:
        """Volumetric heat capacity rho*c_p in J/(m^3 K)."""
        return self.density_kg_m3 * self.heat_capacity_j_kgk


class RackGeometry(_Strict):
    """Geometry and air paths of the zonal rack (server 0 nearest the RCU); see docs/plant.md."""

    n_servers: int = Field(10, ge=1, le=64)
    gpus_per_server: int = Field(8, ge=1, le=16)
    # Server fan flow per powered-on server (m^3/s); rule of thumb 0.07 m^3/s per kW at dT 12 K.
    server_fan_flow_m3s: float = Field(0.18, gt=0.0, le=2.0)
    # Fan flow of a powered-off (standby) server, as a fraction of the on flow (> 0: the standby
    # power must leave the server by some air path).
    standby_fan_flow_frac: float = Field(0.1, ge=0.01, le=1.0)
    # Recirculated hot->cold flow at each server, as a fraction of that server's fan flow
    # (rack total: recirculation_frac * sum of server flows).
    recirculation_frac: float = Field(0.05, ge=0.0, le=0.5)
    # Turbulent exchange (equal flow both ways, mass-neutral) between neighbouring cold zones
    # (Phi^OC mixing part) and neighbouring hot zones (Phi^OH mixing part), as a fraction of the
    # per-server RCU flow Phi_RCU / N. The net aisle through-flows follow from mass balance.
    cold_coupling_frac: float = Field(0.2, ge=0.0, le=5.0)
    hot_coupling_frac: float = Field(0.2, ge=0.0, le=5.0)
    # Share of RCU supply air entering the cold zone of server i: b_i ~ exp(-decay * i).
    supply_distance_decay: float = Field(0.15, ge=0.0, le=2.0)
    # Width (m^3/s) of the smooth split of signed flows into their two directions (leakage into
    # bypass/back-flow, aisle through-flows into forward/backward): softplus instead of max(., 0)
    # keeps the model differentiable for the MPC; net flows are unchanged. 0: sharp split.
    flow_smoothing_m3s: float = Field(0.03, ge=0.0, le=0.5)
    # Zone volumes only set the air residence time V / Phi (0.1-1 s); the zone air is treated
    # as quasi-steady, so they do not change the trajectories at the 1 s step.
    cold_zone_volume_m3: float = Field(0.24, gt=0.0, le=10.0)
    hot_zone_volume_m3: float = Field(0.42, gt=0.0, le=10.0)
    server_heat_capacity_j_k: float = Field(20_000.0, gt=0.0, le=1e7)
    server_base_power_w: float = Field(500.0, ge=0.0, le=5000.0)
    server_standby_power_w: float = Field(30.0, ge=0.0, le=1000.0)


class GpuPowerParams(_Strict):
    """P_GPU(f, U) = a3*f*U + a2*f + a1*U + a0 (W per GPU, f applied clock in MHz, U in [0, 1]).

    Defaults: least-squares fit to the paper's Tables I-II (``simplant.gpu_power.fit_gpu_power``;
    method and errors in docs/gpu-and-serving-model.md). U is the busy fraction.
    """

    a3_w_per_mhz: float = 0.2155
    a2_w_per_mhz: float = 0.0
    a1_w: float = -172.45
    a0_w: float = 40.0
    # Floor and ceiling of the model: an idle V100-SXM2 draws ~40 W (the fit's U = 0 anchor);
    # 300 W is its power limit.
    min_power_w: float = Field(40.0, ge=0.0, le=200.0)
    max_power_w: float = Field(300.0, gt=0.0, le=1000.0)


class GpuThermalParams(_Strict):
    """tau * dtheta/dt = -(theta - theta_cold) + R * P + offset (a settling first-order form)."""

    tau_s: float = Field(60.0, gt=0.0, le=3600.0)
    resistance_k_per_w: float = Field(0.09, gt=0.0, le=2.0)
    offset_k: float = Field(12.0, ge=-20.0, le=60.0)


class CoolingPowerParams(_Strict):
    """COP(T) = cop_a2*T^2 + cop_a1*T + cop_a0; fan power cubic (fan laws) or quadratic (paper)."""

    cop_a2: float = 0.0068
    cop_a1: float = 0.0008
    cop_a0: float = 0.458
    fan_model: Literal["cubic", "quadratic"] = "cubic"
    fan_cubic_w_per_m3s3: float = Field(88.9, ge=0.0)
    fan_quad_d0_w: float = 543.0
    fan_quad_d1_w_per_m3s: float = -955.0
    fan_quad_d2_w_per_m3s2: float = 520.0


class ServingParams(_Strict):
    """Serving-performance model of vLLM pools (``simplant/serving_model.py``).

    Model and GPU constants are specs (Llama-2-7B fp16 on V100-SXM2-16GB); the efficiencies and
    per-step times are fitted to the paper's Tables I-II, except ``per_seq_step_s`` (batch cost,
    not in the tables); derivations in docs/gpu-and-serving-model.md.
    """

    # Llama-2-7B, fp16.
    model_params: float = Field(6.74e9, gt=0.0)
    weight_bytes: float = Field(13.48e9, gt=0.0)
    n_layers: int = Field(32, ge=1)
    d_model: int = Field(4096, ge=1)
    kv_bytes_per_token: float = Field(524_288.0, gt=0.0)  # 2 (K,V) * 32 layers * 4096 * 2 B
    # V100-SXM2-16GB.
    gpu_memory_gib: float = Field(16.0, gt=0.0)
    gpu_memory_utilization: float = Field(0.9, gt=0.0, le=1.0)  # vLLM default
    # Per GPU: CUDA context, activations of the profiling run, NCCL buffers.
    activation_reserve_gib: float = Field(1.5, ge=0.0)
    hbm_bandwidth_gbs: float = Field(900.0, gt=0.0)
    peak_fp16_tflops: float = Field(125.0, gt=0.0)  # tensor cores at hw_max_clock_mhz
    hw_max_clock_mhz: float = Field(1530.0, gt=0.0)  # applied clocks are min(f, this)
    # Achieved share of HBM bandwidth in decode GEMV/attention (STREAM on V100 reaches ~0.9).
    mem_bw_efficiency: float = Field(0.8, gt=0.0, le=1.0)
    # Fitted to Tables I-II (simplant.serving_model.fit_serving_params).
    prefill_flops_efficiency: float = Field(0.7197, gt=0.0, le=1.0)
    step_overhead_s: float = Field(0.013787, ge=0.0)  # per engine step, clock-independent (CPU)
    step_clock_s: float = Field(0.0010780, ge=0.0)  # per step at hw_max_clock_mhz, scales with 1/f
    allreduce_s: float = Field(2.8464e-5, ge=0.0)  # per all-reduce per log2(TP) (2 per layer)
    # Per running sequence per decode step (sampler, detokenizer, block tables; CPU side).
    per_seq_step_s: float = Field(2e-5, ge=0.0)
    max_num_seqs: int = Field(256, ge=1)  # vLLM default
    # Prompt tokens one engine step may batch (vLLM max_num_batched_tokens for a 4k model).
    max_num_batched_tokens: int = Field(4096, ge=1)
    # KV reserved per admitted request: context + this share of its generated tokens
    # (1.0 = worst case; vLLM allocates blocks as tokens are generated).
    kv_reserve_gen_frac: float = Field(1.0, ge=0.0, le=1.0)
    # Calibration jobs: Table II column n = (n - gen) context + gen generated tokens, batch 1.
    calib_gen_tokens: int = Field(128, ge=1)
    # Table I job (its split is not stated): fits the TP2/TP4/TP8 latency ratios only.
    table_i_ctx_tokens: int = Field(512, ge=1)
    table_i_gen_tokens: int = Field(16, ge=1)
    # Reference token mix for profiled capacities: Azure 2023 conv+code request means.
    ref_ctx_tokens: float = Field(1434.0, gt=0.0)
    ref_gen_tokens: float = Field(154.0, gt=0.0)


class PlantParams(_Strict):
    air: AirParams = AirParams()
    rack: RackGeometry = RackGeometry()
    gpu_power: GpuPowerParams = GpuPowerParams()
    gpu_thermal: GpuThermalParams = GpuThermalParams()
    cooling_power: CoolingPowerParams = CoolingPowerParams()
    serving: ServingParams = ServingParams()
    # Initial temperature of every zone, server and GPU when a simulation starts (deg C).
    initial_temp_c: float = Field(24.0, ge=0.0, le=60.0)

    @model_validator(mode="after")
    def _check(self) -> PlantParams:
        return self
