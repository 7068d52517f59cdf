"""The one typed, validated coolserve configuration: YAML file + environment overrides.

Load with :func:`load_config`. Every field has a unit in its name and an allowed range; an
invalid value is rejected before anything starts, with a message naming the field path and the
allowed range. Environment overrides use ``COOLSERVE__<SECTION>__<FIELD>=value`` (double
underscores separate nesting levels; the value is parsed as a YAML scalar), e.g.
``COOLSERVE__PLANT__RACK__N_SERVERS=8``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from daemon.job_classes import ClassThresholds
from simplant.params import PlantParams

ENV_PREFIX = "COOLSERVE__"


class ConfigError(ValueError):
    """Raised for an invalid configuration; the message lists every offending field."""


class _Section(BaseModel):
    # NaN and inf are refused everywhere (an unbounded float field would take them silently)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LimitsConfig(_Section):
    """Actuator bounds and thermal limits. Thermal limits outrank every optimizer and override."""

    supply_min_c: float = Field(18.0, ge=5.0, le=35.0)
    supply_max_c: float = Field(27.0, ge=5.0, le=35.0)
    airflow_min_m3s: float = Field(0.9, gt=0.0, le=20.0)
    airflow_max_m3s: float = Field(3.0, gt=0.0, le=20.0)
    # Cold aisle / server inlet limit (ASHRAE recommended 27, allowable A1 32).
    cold_max_c: float = Field(27.0, ge=10.0, le=45.0)
    return_max_c: float = Field(45.0, ge=20.0, le=90.0)
    # GPU die temperature: soft limit used by the optimizers, hard limit that forces safe mode.
    gpu_max_c: float = Field(55.0, ge=30.0, le=95.0)
    gpu_hard_max_c: float = Field(80.0, ge=30.0, le=95.0)
    # Safe mode (coldest supply, most airflow, lowest clocks) lasts at least this long after
    # its last trigger (a hot GPU, failed telemetry, a failed layer loop), in seconds.
    safe_mode_hold_s: float = Field(120.0, ge=5.0, le=3600.0)

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.supply_min_c > self.supply_max_c:
            raise ValueError("supply_min_c must be <= supply_max_c")
        if self.airflow_min_m3s > self.airflow_max_m3s:
            raise ValueError("airflow_min_m3s must be <= airflow_max_m3s")
        if self.gpu_max_c > self.gpu_hard_max_c:
            raise ValueError("gpu_max_c must be <= gpu_hard_max_c")
        if self.cold_max_c <= self.supply_min_c:
            raise ValueError(
                "cold_max_c must be above supply_min_c (the cold aisle is never colder than the "
                "supply air, so no setpoint could meet it)"
            )
        return self


class DvfsConfig(_Section):
    profile_path: str | None = None  # None: the shipped V100 / Llama-2-7B profile
    solver: Literal["enumerate", "milp"] = "enumerate"
    min_hold_s: float = Field(2.0, ge=0.0, le=600.0)
    hysteresis_mhz: float = Field(50.0, ge=0.0, le=1000.0)
    # Clock of a GPU that belongs to an active server but to no pool.
    idle_clock: Literal["min", "default"] = "min"
    # Profile levels -> device clocks (docs/dvfs-and-dispatch.md): snap down to the nearest
    # supported clock, or scale by ratio first (None: device max / highest profiled level).
    clock_map_mode: Literal["snap_down", "ratio"] = "snap_down"
    clock_ratio: float | None = Field(None, gt=0.0, le=4.0)
    # MILP backend when solver is "milp" (auto: HiGHS if available, else the bundled CBC).
    milp_solver: Literal["auto", "highs", "cbc"] = "auto"
    # Shift the profile's temperatures by (measured - profiled at the current clock).
    live_temperature_offset: bool = True
    # Eq. 10's per-class latency bound: at most this much slower than the class's profiled
    # latency at the fastest applied clock (and never above the profile's SLO bound).
    max_slowdown_frac: float = Field(0.15, ge=0.0, le=10.0)
    # Queue boost (daemon/controllers/queue_boost.py): with every server on and jobs waiting,
    # raise all pools' clock floor one profiled level per trigger up to boost_max_mhz. Off by
    # default: it buys SLO on saturated days at a large cooling cost (docs/evaluation.md).
    queue_boost: bool = False
    boost_up_waiting_per_pool: float = Field(8.0, gt=0.0, le=10_000.0)
    boost_down_waiting_per_pool: float = Field(2.0, ge=0.0, le=10_000.0)
    boost_hold_s: float = Field(120.0, ge=0.0, le=3600.0)
    # What raises the floor: "expected_wait" (default), the expected wait (s) of a job joining
    # the queues = jobs waiting / the rack's completion rate, against boost_up_wait_s /
    # boost_down_wait_s; "waiting", jobs waiting per pool against boost_up_waiting_per_pool /
    # boost_down_waiting_per_pool.
    boost_trigger: Literal["waiting", "expected_wait"] = "expected_wait"
    boost_up_wait_s: float = Field(5.0, gt=0.0, le=3600.0)
    boost_down_wait_s: float = Field(2.0, ge=0.0, le=3600.0)
    # None: the device default application clock (the baseline's, 1312 MHz on V100-SXM2).
    boost_max_mhz: int | None = Field(None, ge=1, le=10_000)


class TpConfig(_Section):
    window_s: float = Field(300.0, ge=10.0, le=3600.0)
    modes: tuple[int, ...] = Field((2, 4, 8), min_length=1)
    solver: Literal["cbc", "highs", "auto"] = "auto"
    # Time a pool needs to start (vLLM server restart), charged against a switch's saving.
    reconfig_cost_s: float = Field(60.0, ge=0.0, le=3600.0)
    # Target utilisation of a pool's profiled capacity when covering forecast demand.
    capacity_headroom_frac: float = Field(0.5, ge=0.0, le=0.9)
    # Objective counts GPUs of active servers that hold no pool at their idle power.
    count_idle_gpus: bool = True
    # Fewest pools to run whenever the GPU budget allows (somewhere to send requests).
    min_pools: int = Field(1, ge=0, le=64)
    # Power charged for a starting pool during reconfig_cost_s: its profiled busy or idle power.
    reconfig_power: Literal["busy", "idle"] = "busy"
    # Host-side power of one pool's server process, per pool in the MILP objective (breaks
    # near-ties between e.g. one TP8 and two TP4 pools toward fewer processes).
    pool_overhead_w: float = Field(1.0, ge=0.0, le=1000.0)
    # A window plans for the highest demand planned over this many seconds, so pools are
    # stopped only after demand stayed lower that long (0: plan each window for its own demand).
    scale_in_stabilization_s: float = Field(1800.0, ge=0.0, le=86400.0)

    @model_validator(mode="after")
    def _distinct_modes(self) -> TpConfig:
        if len(set(self.modes)) != len(self.modes):
            raise ValueError(f"tp.modes lists a TP degree twice: {list(self.modes)}")
        return self


class LanesConfig(_Section):
    """Prompt lanes (daemon/controllers/prompt_lanes.py, docs/evaluation.md): long prompts and
    short prompts on separate pools, each lane dispatched by Algorithm 1, under the policies
    that enable them (coolserve, coolserve-pid, oracle)."""

    enabled: bool = True
    # Prompts with at least this many tokens take the long lane.
    prompt_threshold_tokens: int = Field(1024, ge=1, le=10_000_000)
    # A job's work = prompt tokens + this x generated tokens (decode vs prefill cost per token).
    gen_token_weight: float = Field(24.0, ge=0.0, le=1000.0)
    # The long lane's share of the work before any job was served.
    initial_long_share: float = Field(0.7, gt=0.0, lt=1.0)
    # Time constant of the measured work shares; the split is redone every TP window.
    share_tau_s: float = Field(1800.0, gt=0.0, le=86400.0)
    # Long prompts overflow to the short lane while the long lane holds more than this many
    # times the short lane's jobs in flight per unit of capacity (None: never).
    overflow_ratio: float | None = Field(4.0, gt=0.0, le=100.0)


class PriorityConfig(_Section):
    """Job priority (daemon/controllers/job_priority.py, docs/dvfs-and-dispatch.md): the order
    in which a pool starts its waiting jobs, sent to vLLM as the request's ``priority`` (vLLM
    runs with ``--scheduling-policy priority``), under the policies that enable it (coolserve,
    coolserve-pid, oracle). ``fcfs``: vLLM's default order, no priority sent."""

    mode: Literal["fcfs", "shortest_prompt", "class", "class_then_prompt"] = "shortest_prompt"
    # A ``priority`` the client sets itself is forwarded unchanged when true (it then competes
    # with coolserve's values: a client's 0 starts before every prompt); false replaces it.
    honor_client_priority: bool = True
    # Aging: a job's priority grows by this much per second of its arrival time, so a job is
    # overtaken only by jobs arriving within (its priority - theirs) / aging_per_s seconds
    # after it (prompt tokens per s under shortest_prompt; 0: no aging, a long prompt can wait
    # as long as shorter ones keep arriving).
    aging_per_s: float = Field(0.0, ge=0.0, le=1e6)


class SizingConfig(_Section):
    period_s: float = Field(1800.0, ge=60.0, le=86400.0)
    # N = ceil((1 + headroom) * L30 / C8): 0.45 plans servers at <= 69 % of TP8 saturation
    # throughput at the profile's clock; the queue guard adds servers when queues build and the
    # scale-in stabilisation keeps them (chosen on the seed-1 day, docs/evaluation.md).
    headroom_frac: float = Field(0.45, ge=0.0, le=4.0)
    min_servers: int = Field(1, ge=0, le=64)
    # Queue guard: this many waiting jobs per pool on two telemetry ticks re-plans at once.
    queue_guard_waiting_per_pool: float = Field(8.0, gt=0.0, le=10_000.0)
    # ... and plans for (1 + this) x the demand until the next window.
    queue_guard_boost_frac: float = Field(0.5, ge=0.0, le=10.0)
    # A queue over this many times the guard's limit that would not clear within a window at the
    # rate it shrank since the last re-plan re-plans again with more servers (escalation).
    queue_guard_escalate_factor: float = Field(4.0, ge=1.0, le=1000.0)
    # Scale down only if the forecast still fits with this extra fraction (0 disables).
    scale_down_hysteresis_frac: float = Field(0.05, ge=0.0, le=1.0)
    # Size for the highest demand planned over this many seconds (the periodic decision and
    # the queue guard's re-sizes), so servers go to standby only after demand stayed lower
    # that long (0: each decision sizes for its own forecast).
    scale_in_stabilization_s: float = Field(1800.0, ge=0.0, le=86400.0)


class MpcConfig(_Section):
    # Decision period (s). 60 s, the slow end of the paper's 30-60 s: the same energy and
    # temperatures as 30 s on the default day at half the solves (docs/cooling-control.md);
    # a switched server triggers a decision at once, and safety runs on telemetry (5 s).
    sample_s: float = Field(60.0, ge=1.0, le=600.0)
    horizon_steps: int = Field(2, ge=1, le=50)
    # Slew limits per decision step (2 K and 0.5 m^3/s per 30 s as rates); scale them with
    # sample_s to keep the same actuator rates.
    supply_slew_c_per_step: float = Field(4.0, gt=0.0, le=20.0)
    airflow_slew_m3s_per_step: float = Field(1.0, gt=0.0, le=20.0)
    max_iterations: int = Field(100, ge=5, le=10_000)
    # Back-off (K) from the cold, return and GPU limits inside the optimizer (model mismatch).
    temp_margin_c: float = Field(0.5, ge=0.0, le=10.0)
    # Also require the steady state at the last planned input and load to meet the limits
    # (a terminal constraint: a 2-step horizon cannot see a GPU creeping up over minutes).
    terminal_steady_state: bool = True
    # Weight (kW per unit^2) of the squared move size in normalised units; helps convergence.
    move_penalty_kw: float = Field(0.01, ge=0.0, le=100.0)
    # SLSQP objective tolerance (kW) and forward-difference step (normalised input units).
    tolerance_kw: float = Field(1e-4, gt=0.0, le=1.0)
    fd_step: float = Field(1e-6, gt=0.0, le=1e-2)
    # Offset-free correction of the GPU prediction from the one-sample prediction error
    # (used when decide() gets elapsed_s): gain per decision (0 disables) and bound (K).
    gpu_bias_gain: float = Field(0.5, ge=0.0, le=1.0)
    gpu_bias_max_c: float = Field(5.0, ge=0.0, le=30.0)
    # coolserve's own GPU operating target inside the MPC (deg C; None: limits.gpu_max_c). The
    # knob that trades cooling energy for cooler GPUs (docs/cooling-control.md).
    # Default 43.6 C on the mean: the -17 % mean-temperature goal of issue 4 against the
    # baseline's 51.97 C (43.14 C) plus temp_margin_c.
    gpu_target_c: float | None = Field(43.6, ge=20.0, le=95.0)
    # What the target bounds: the mean GPU temperature of the powered-on servers ("mean", the
    # temperature metric of docs/evaluation.md; every GPU still obeys limits.gpu_max_c), or
    # every GPU ("hottest", 44 C was the default until 2026-12-12).
    gpu_target_of: Literal["hottest", "mean"] = "mean"


class PidConfig(_Section):
    """PID on return-air temperature driving the supply-air setpoint (gains per second).

    Defaults are tuned for the simplant rack (docs/cooling-control.md): the paper's gains
    (kp 4.5, ki_per_s 0.18, kd_s 0.1) put this plant into a 60 s limit cycle between the supply
    limits, because the return responds within one sample (feedthrough ~0.3 K/K).
    """

    kp: float = Field(1.0, ge=0.0, le=1000.0)
    ki_per_s: float = Field(0.03, ge=0.0, le=1000.0)
    kd_s: float = Field(0.1, ge=0.0, le=1000.0)
    return_setpoint_c: float = Field(32.0, ge=15.0, le=80.0)
    sample_s: float = Field(30.0, ge=1.0, le=600.0)
    fixed_airflow_m3s: float = Field(2.5, gt=0.0, le=20.0)
    # Supply setpoint at zero error and zero integral; None: the middle of the output range.
    bias_supply_c: float | None = Field(None, ge=5.0, le=35.0)
    # The output never exceeds limits.cold_max_c minus this (K): the cold zones run warmer than
    # the supply by the recirculated share (0.2-0.7 K in the default rack at 2.5 m^3/s).
    inlet_margin_c: float = Field(0.5, ge=0.0, le=10.0)


class ServingConfig(_Section):
    backend: Literal["sim", "vllm"] = "sim"
    model: str = "llama-2-7b"
    served_model_name: str = "llama-2-7b"
    launch_command: tuple[str, ...] = ("python", "-m", "vllm.entrypoints.openai.api_server")
    extra_args: tuple[str, ...] = ()
    base_port: int = Field(8100, ge=1024, le=65000)
    health_timeout_s: float = Field(300.0, gt=0.0, le=3600.0)
    drain_timeout_s: float = Field(600.0, gt=0.0, le=7200.0)
    restart_backoff_s: float = Field(2.0, gt=0.0, le=600.0)
    restart_backoff_max_s: float = Field(60.0, gt=0.0, le=3600.0)
    log_dir: str = "runs/vllm-logs"
    # vLLM process pools (adapters/serving/vllm_process.py; placeholders: docs/proxy.md).
    host: str = "127.0.0.1"
    append_standard_args: bool = True  # add --model/--served-model-name/--host/--port/--tp
    env: dict[str, str] = Field(default_factory=dict)  # extra env of every server
    env_by_tp: dict[int, dict[str, str]] = Field(default_factory=dict)  # extra env per TP
    health_interval_s: float = Field(2.0, gt=0.0, le=600.0)
    max_restarts: int = Field(5, ge=0, le=1000)
    stop_timeout_s: float = Field(30.0, gt=0.0, le=600.0)


class ProxyConfig(_Section):
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1024, le=1 << 30)
    upstream_timeout_s: float = Field(600.0, gt=0.0, le=86400.0)
    retry_after_s: int = Field(5, ge=1, le=3600)
    connect_timeout_s: float = Field(5.0, gt=0.0, le=600.0)
    # Idle upstream connections are closed after this long: below the pools' own keep-alive
    # (vLLM's server closes idle ones after 5 s), so the proxy never sends on a connection
    # the server is closing.
    upstream_keepalive_s: float = Field(4.0, gt=0.0, le=3600.0)
    # Streamed events between router.progress calls (a job outgrowing its class).
    progress_every: int = Field(16, ge=1, le=100_000)
    # How long a pool that could not be reached stays out of dispatch.
    exclude_for_s: float = Field(5.0, ge=0.0, le=3600.0)
    # Length fallback classifier: assumed output of a request without max_tokens.
    expected_gen_tokens: int = Field(128, ge=1, le=1_000_000)
    # Prompt tokens estimated per image part of a chat message (the text is estimated at 4
    # characters per token); 576: LLaVA-1.5's 24 x 24 patches. Set it to the served model's.
    image_tokens_est: int = Field(576, ge=0, le=1_000_000)
    # A classifier that has not answered a request within this long (a wedged model thread)
    # is answered for by the length rule, so classification never holds a request up.
    classify_timeout_s: float = Field(1.0, gt=0.0, le=60.0)
    # At stop, requests in flight get this long to finish (new connections are refused
    # meanwhile) before the proxy closes; a second stop signal cuts it short.
    drain_timeout_s: float = Field(60.0, ge=0.0, le=3600.0)


class ForecasterConfig(_Section):
    """Token-demand forecaster (see docs/predictors.md). Model settings must match the file."""

    # None: the shipped default model (if use_default_model), else no model (fallback only).
    model_path: str | None = None
    use_default_model: bool = True
    fallback: Literal["persistence", "ridge"] = "ridge"
    step_s: float = Field(1800.0, ge=60.0, le=86400.0)
    # The LSTM's input step (s) and window length (input steps). None: whatever the model file
    # says (its input step must divide step_s); a value is checked against the file.
    input_step_s: float | None = Field(None, ge=60.0, le=86400.0)
    lookback_steps: int | None = Field(None, ge=2, le=2016)
    features: tuple[Literal["log_ctx", "log_gen", "tod_sin", "tod_cos"], ...] = (
        "log_ctx",
        "log_gen",
    )
    # Default length of an observe() window when the caller gives none.
    observation_s: float = Field(300.0, gt=0.0, le=86400.0)
    lstm_min_history_steps: int = Field(4, ge=1, le=2016)
    ridge_min_history_steps: int = Field(12, ge=3, le=2016)
    ridge_lags: int = Field(4, ge=1, le=96)
    ridge_alpha: float = Field(1.0, ge=0.0, le=1e6)
    # Blend the LSTM with the ridge AR stored in its model file, if it has one (the shipped
    # model does: weight 0.3; docs/predictors.md). False: the LSTM alone.
    ridge_blend: bool = True
    # Forecast rate before anything has been observed (tokens/s). None: unknown, and the
    # planning layers keep every server and pool on until demand has been observed (fail safe;
    # a daemon started cold under load must not size the rack for a guess).
    prior_tokens_per_s: float | None = Field(None, ge=0.0, le=1e9)
    max_history_steps: int = Field(672, ge=8, le=100_000)
    # Local time of day = (t_s + tod_offset_s) mod 86400 (t_s = 0 is local midnight by default).
    tod_offset_s: float = Field(0.0, ge=-86400.0, le=86400.0)
    # Sub-step horizons (e.g. the 5-min forecast): geometric blend of the step forecast's rate
    # with the rate observed over the last substep_recent_s (weight 0: uniform split only).
    substep_recent_s: float = Field(600.0, gt=0.0, le=86400.0)
    substep_recent_weight: float = Field(0.75, ge=0.0, le=1.0)
    # A model forecast more than this factor above or below the last valid step is refused and
    # the chain answers (ridge fallback, then persistence): windows unlike the training data,
    # e.g. hours of zeros before traffic resumed. None: no guard (docs/predictors.md).
    max_step_ratio: float | None = Field(3.0, gt=1.0, le=1e6)
    # The LSTM (and its blend) is not run on a window holding a valid step more than this
    # factor below the window's median (an idle period: zero-token steps); persistence answers.
    # None: no check.
    max_window_dip: float | None = Field(10.0, gt=1.0, le=1e12)
    # Finer-step model (e.g. 600 s) answering horizons shorter than step_s; its step and
    # lookback come from its file; None: the shipped 10-min model if use_default_model and
    # use_default_substep_model.
    # When it cannot answer (no model, too little history, bad output), the blend above is used.
    substep_model_path: str | None = None
    use_default_substep_model: bool = True

    @model_validator(mode="after")
    def _input_step_divides(self) -> ForecasterConfig:
        if self.input_step_s is not None:
            r = self.step_s / self.input_step_s
            if r < 1 or abs(r - round(r)) > 1e-9:
                raise ValueError(
                    f"input_step_s ({self.input_step_s:g} s) must divide step_s ({self.step_s:g} s)"
                )
        return self


class ClassifierConfig(_Section):
    """Job classifier (docs/predictors.md). ``default``: TF-IDF + LR (``model_path`` a .npz/.json,
    None = the shipped model); ``transformer``: a fine-tuned model directory or hub id (offline);
    ``length``: the prompt-length rule."""

    kind: Literal["default", "transformer", "length"] = "default"
    model_path: str | None = None
    client_history: bool = True
    max_length_tokens: int = Field(256, ge=8, le=4096)  # transformer input truncation
    torch_threads: int = Field(0, ge=0, le=256)  # 0: leave torch's default
    # Transformer path: int8 dynamic quantization of the Linear layers at load (CPU): p99
    # 25 vs 58 ms, accuracy 58.1 vs 59.9 % on the ShareGPT val split (docs/predictors.md).
    quantize: Literal["none", "dynamic_int8"] = "dynamic_int8"
    # Micro-batch collection window; 0: batches form while the worker is busy, no timer
    # (c1/c32 added proxy latency +1.0/-0.1 vs +2.1/+2.0 ms at 1 ms, docs/proxy.md).
    batch_window_ms: float = Field(0.0, ge=0.0, le=50.0)
    max_batch: int = Field(32, ge=1, le=1024)
    history_k_half: float = Field(4.0, gt=0.0, le=1e6)  # responses for half weight on history
    history_decay: float = Field(0.98, gt=0.0, le=1.0)  # per-observation forgetting factor
    history_max_clients: int = Field(10_000, ge=1, le=10_000_000)
    fallback_on_error: bool = True  # use the length rule when the model fails on a request


class GpuAdapterConfig(_Section):
    adapter: Literal["sim", "nvml"] = "sim"
    device_indices: tuple[int, ...] | None = None
    # Memory clock whose graphics-clock list is used (None: the highest, as inference runs).
    memory_clock_mhz: int | None = Field(None, ge=100, le=20_000)
    # Restore every GPU control the daemon changed when it stops (GpuControlSession).
    restore_on_exit: bool = True
    # Real GPUs: clock writes on a worker thread (adapters/gpu/background.py), newest per GPU
    # wins, so NVML calls never stall the event loop the proxy shares; a refused write is
    # raised by the next write to that GPU.
    background_writes: bool = True
    # Real GPUs: readings (power, temperature, clock, utilisation, energy: six NVML calls per
    # GPU) taken on a worker thread every read_poll_s; the daemon reads the newest. 0: read on
    # the caller's thread. A reading older than read_stale_s counts as failed telemetry.
    read_poll_s: float = Field(1.0, ge=0.0, le=60.0)
    read_stale_s: float = Field(10.0, gt=0.0, le=600.0)

    @model_validator(mode="after")
    def _stale_after_poll(self) -> GpuAdapterConfig:
        if self.read_poll_s > 0 and self.read_stale_s <= self.read_poll_s:
            raise ValueError(
                f"gpu.read_stale_s ({self.read_stale_s:g} s) must exceed gpu.read_poll_s "
                f"({self.read_poll_s:g} s)"
            )
        return self


class CoolingAdapterConfig(_Section):
    """The cooling unit and, for ``adapter: modbus``, its register map (docs/cooling-unit.md).

    Defaults model a Vertiv Liebert iCOM v4 unit: 40020 supply-air setpoint (whole deg C),
    40019 maximum fan speed (%), 40448 BMS timeout (min). Measurement points have no default:
    take them from the unit's Modbus map (unset ones read as NaN).
    """

    class Point(_Section):
        """One Modbus value: engineering value = raw / scale, in ``unit``."""

        # Register number as printed in the vendor map (e.g. 40020); the protocol address is
        # register_number - address_offset.
        register_number: int = Field(ge=0, le=500_000)
        table: Literal["holding", "input"] = "holding"
        data_type: Literal["int16", "uint16", "int32", "uint32"] = "int16"
        # Raw counts per unit: 1 for whole degrees, 10 for tenths.
        scale: float = Field(1.0, gt=0.0, le=1e6)
        unit: Literal["C", "F", "%", "min", "s", "W", "kW"] = "C"

    adapter: Literal["sim", "modbus"] = "sim"
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    unit_id: int = Field(1, ge=0, le=247)
    heartbeat_s: float = Field(10.0, gt=0.0, le=3600.0)
    timeout_s: float = Field(3.0, gt=0.0, le=60.0)
    # Real units: I/O on a worker thread (adapters/cooling/background.py) so a slow or lost
    # unit never blocks the event loop the proxy shares; readings polled every poll_s and
    # refused as stale after 3 x poll_s.
    background_io: bool = True
    poll_s: float = Field(5.0, gt=0.0, le=600.0)
    # Retries of a request after a timeout (pymodbus); 0 fails fastest.
    retries: int = Field(1, ge=0, le=5)
    # 40001: vendor maps number holding registers from 40001 (Modicon); 40000 for maps that
    # count from 40000; 0 when register_number is already the protocol address.
    address_offset: int = Field(40001, ge=0, le=400_001)
    word_order: Literal["big", "little"] = "big"  # of 32-bit values
    # Airflow at 100 % fan speed, for airflow_m3s <-> fan %.
    max_airflow_m3s: float = Field(3.0, gt=0.0, le=50.0)
    min_fan_pct: float = Field(0.0, ge=0.0, le=100.0)
    supply_setpoint: Point = Point(register_number=40020, unit="C")
    fan_max_pct: Point = Point(register_number=40019, unit="%")
    bms_timeout: Point = Point(register_number=40448, unit="min")
    # Value the heartbeat writes to bms_timeout: the unit takes back control this long after
    # the last write from the supervisor.
    bms_timeout_min: float = Field(5.0, gt=0.0, le=1440.0)
    # Also rewrite the last setpoints on each heartbeat (units whose watchdog watches them).
    heartbeat_rewrites_setpoints: bool = False
    # Optional fan-mode point written once before the first setpoint (e.g. 40274 = 1 manual).
    fan_mode: Point | None = None
    fan_mode_value: int = Field(1, ge=0, le=65535)
    supply_temp: Point | None = None
    return_temp: Point | None = None
    fan_speed_pct: Point | None = None
    power: Point | None = None
    restore_on_close: bool = True

    @model_validator(mode="before")
    @classmethod
    def _partial_points(cls, data: Any) -> Any:
        """A partial override of a defaulted point (e.g. only ``scale``) keeps its other fields."""
        if not isinstance(data, dict):
            return data
        out = dict(data)
        for name in ("supply_setpoint", "fan_max_pct", "bms_timeout"):
            given = out.get(name)
            if isinstance(given, dict):
                default = cls.model_fields[name].default.model_dump()
                out[name] = {**default, **given}
        return out

    @model_validator(mode="after")
    def _units(self) -> CoolingAdapterConfig:
        allowed = {
            "supply_setpoint": ("C", "F"),
            "supply_temp": ("C", "F"),
            "return_temp": ("C", "F"),
            "fan_max_pct": ("%",),
            "fan_speed_pct": ("%",),
            "bms_timeout": ("min", "s"),
            "power": ("W", "kW"),
        }
        for name, units in allowed.items():
            point = getattr(self, name)
            if point is not None and point.unit not in units:
                raise ValueError(f"{name}.unit must be one of {', '.join(units)}")
        if self.heartbeat_s >= self.bms_timeout_min * 60.0:
            raise ValueError("heartbeat_s must be shorter than bms_timeout_min * 60")
        return self


class ApiConfig(_Section):
    host: str = "127.0.0.1"
    port: int = Field(8090, ge=1, le=65535)


class CoolserveConfig(_Section):
    plant: PlantParams = PlantParams()
    limits: LimitsConfig = LimitsConfig()
    classes: ClassThresholds = ClassThresholds()
    dvfs: DvfsConfig = DvfsConfig()
    tp: TpConfig = TpConfig()
    lanes: LanesConfig = LanesConfig()
    priority: PriorityConfig = PriorityConfig()
    sizing: SizingConfig = SizingConfig()
    mpc: MpcConfig = MpcConfig()
    pid: PidConfig = PidConfig()
    serving: ServingConfig = ServingConfig()
    proxy: ProxyConfig = ProxyConfig()
    forecaster: ForecasterConfig = ForecasterConfig()
    classifier: ClassifierConfig = ClassifierConfig()
    gpu: GpuAdapterConfig = GpuAdapterConfig()
    cooling_unit: CoolingAdapterConfig = CoolingAdapterConfig()
    api: ApiConfig = ApiConfig()

    @model_validator(mode="after")
    def _cross(self) -> CoolserveConfig:
        for m in self.tp.modes:
            if m < 1 or m > self.plant.rack.gpus_per_server or self.plant.rack.gpus_per_server % m:
                raise ValueError(
                    f"tp.modes entry {m} must divide plant.rack.gpus_per_server "
                    f"({self.plant.rack.gpus_per_server})"
                )
        if self.sizing.min_servers > self.plant.rack.n_servers:
            raise ValueError("sizing.min_servers must be <= plant.rack.n_servers")
        cu, lim = self.cooling_unit, self.limits
        if cu.adapter == "modbus":  # every setpoint within the limits must be writable
            if lim.airflow_max_m3s > cu.max_airflow_m3s:
                raise ValueError(
                    f"limits.airflow_max_m3s ({lim.airflow_max_m3s:g}) exceeds "
                    f"cooling_unit.max_airflow_m3s ({cu.max_airflow_m3s:g}, 100 % fan): the "
                    "safe setpoint (most airflow) could never be written"
                )
            sp = cu.supply_setpoint
            for name in ("supply_min_c", "supply_max_c"):  # a limit off the register's grid
                why = _off_grid(getattr(lim, name), sp.unit, sp.scale, name == "supply_max_c")
                if why:
                    raise ValueError(f"limits.{name} {why}")
            low_pct = 100.0 * lim.airflow_min_m3s / cu.max_airflow_m3s
            if low_pct < cu.min_fan_pct - 1e-9:  # the adapter's own tolerance
                raise ValueError(
                    f"limits.airflow_min_m3s ({lim.airflow_min_m3s:g}) is {low_pct:.1f} % fan, "
                    f"below cooling_unit.min_fan_pct ({cu.min_fan_pct:g} %)"
                )
        problems = _plant_problems(self.plant, self.limits, self.tp.modes)
        if problems:
            raise ValueError("; ".join(problems))
        return self


def _off_grid(limit_c: float, unit: str, scale: float, upper: bool) -> str | None:
    """Why setpoints within a supply limit (deg C; ``upper``: a maximum) can be written past it
    by a setpoint register in ``unit`` (C or F) with ``scale`` raw counts per unit (writes round
    to the nearest step), or None (also for other units). A maximum whose raw value lies less
    than half a step above a step is safe: every setpoint below it rounds to that step or lower
    (and a minimum likewise below a step)."""
    if unit not in ("C", "F"):
        return None
    to_raw = (lambda c: c * scale) if unit == "C" else (lambda c: (c * 9 / 5 + 32) * scale)
    from_raw = (lambda r: r / scale) if unit == "C" else (lambda r: (r / scale - 32) * 5 / 9)
    raw = to_raw(limit_c)
    past = raw - math.floor(raw) if upper else math.ceil(raw) - raw  # towards the outside
    if abs(raw - round(raw)) <= 1e-6 or past < 0.5 - 1e-9:
        return None
    safe = from_raw(math.floor(raw) if upper else math.ceil(raw))
    return (
        f"({limit_c:g} C) lies between two steps of the unit's supply setpoint register (scale "
        f"{scale:g} per {unit}): a setpoint near it would be rounded to the step "
        f"{'above' if upper else 'below'}, past the limit; the step {'below' if upper else 'above'}"
        f" it, {safe:.6g} C, is safe"
    )


def _plant_problems(plant: PlantParams, limits: LimitsConfig, tp_modes: list[int]) -> list[str]:
    """Plant parameters that no field range can catch alone but that would fail the first
    simulation step or controller call: a COP <= 0 within the supply range, a GPU power floor
    above its ceiling, a model that does not fit the GPUs of a TP mode."""
    from simplant.cooling_power import cop
    from simplant.serving_model import ServingModel

    out = []
    cp, lo, hi = plant.cooling_power, limits.supply_min_c, limits.supply_max_c
    temps = [lo, hi]
    if cp.cop_a2 != 0.0 and lo < -cp.cop_a1 / (2.0 * cp.cop_a2) < hi:
        temps.append(-cp.cop_a1 / (2.0 * cp.cop_a2))  # the parabola's extremum
    bad = [t for t in temps if cop(t, cp) <= 0.0]
    if bad:
        out.append(
            f"plant.cooling_power.cop_a2/cop_a1/cop_a0 give COP {cop(bad[0], cp):.3g} <= 0 at "
            f"{bad[0]:.3g} C, within limits.supply_min_c..supply_max_c ({lo:g}..{hi:g} C)"
        )
    if cp.fan_model == "quadratic":  # the paper's fan fit: no negative power in the range
        flows = [limits.airflow_min_m3s, limits.airflow_max_m3s]
        lo_q, hi_q = flows
        if cp.fan_quad_d2_w_per_m3s2 != 0.0:
            vertex = -cp.fan_quad_d1_w_per_m3s / (2.0 * cp.fan_quad_d2_w_per_m3s2)
            if lo_q < vertex < hi_q:
                flows.append(vertex)
        fan = [
            cp.fan_quad_d0_w + cp.fan_quad_d1_w_per_m3s * q + cp.fan_quad_d2_w_per_m3s2 * q * q
            for q in flows
        ]
        if min(fan) < 0.0:
            q = flows[fan.index(min(fan))]
            out.append(
                f"plant.cooling_power.fan_quad_d0_w/d1/d2 give fan power {min(fan):.3g} W < 0 at "
                f"{q:.3g} m3/s, within limits.airflow_min_m3s..airflow_max_m3s "
                f"({lo_q:g}..{hi_q:g} m3/s)"
            )
    gp = plant.gpu_power
    if gp.min_power_w > gp.max_power_w:
        out.append("plant.gpu_power.min_power_w must be <= plant.gpu_power.max_power_w")
    model = ServingModel(plant.serving)
    no_fit = []
    for m in tp_modes:
        try:
            model.kv_capacity_tokens(m)
        except ValueError:
            no_fit.append(f"TP{m}")
    if no_fit:
        out.append(
            f"plant.serving: the model (weight_bytes {plant.serving.weight_bytes:.4g}) does not "
            f"fit the GPUs of {', '.join(no_fit)} (gpu_memory_gib x gpu_memory_utilization, less "
            "activation_reserve_gib, per GPU; or drop those tp.modes)"
        )
    return out


def _env_overrides(environ: Mapping[str, str]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, raw in environ.items():
        if not key.startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in key[len(ENV_PREFIX) :].split("__") if p]
        if not path:
            continue
        node = tree
        for p in path[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"environment variable {key}: conflicting override path")
        try:
            node[path[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(
                f"environment variable {key}: cannot parse value {raw!r}: {_yaml_error(e)}"
            ) from None
    return tree


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def format_validation_error(err: ValidationError) -> str:
    lines = ["invalid configuration:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(root)"
        msg = e["msg"]
        ctx = e.get("ctx") or {}
        bounds = [f"{k} {ctx[k]}" for k in ("ge", "gt", "le", "lt") if k in ctx]
        rng = f" (allowed: {', '.join(bounds)})" if bounds else ""
        got = e.get("input")
        got_s = "" if isinstance(got, dict) else f"; got {got!r}"
        lines.append(f"  {loc}: {msg}{rng}{got_s}")
    return "\n".join(lines)


def config_from_mapping(data: Mapping[str, Any]) -> CoolserveConfig:
    try:
        return CoolserveConfig.model_validate(dict(data))
    except ValidationError as e:
        raise ConfigError(format_validation_error(e)) from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (YAML keeps the last silently:
    a section written twice would lose the first one's settings)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<:` merges, it is no key
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the base constructor names it
                break
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"key {key!r} given twice (first at line {first})",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def _yaml_error(e: yaml.YAMLError) -> str:
    """A YAML error on one line: where, and what (PyYAML's own text spans several lines)."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e)
    context = getattr(e, "context", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    what = f"{problem} ({context})" if context else problem
    return " ".join(f"{where}{what}".split())


def load_config(
    path: str | os.PathLike[str] | None = None, environ: Mapping[str, str] | None = None
) -> CoolserveConfig:
    """Load and validate the config: defaults < YAML file < environment overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as e:
            raise ConfigError(f"cannot read config file {p}: {e.strerror}") from None
        except UnicodeDecodeError as e:
            line = e.object[: e.start].count(b"\n") + 1
            raise ConfigError(
                f"config file {p}: line {line}: not UTF-8 text (byte 0x{e.object[e.start]:02x})"
            ) from None
        try:
            loaded = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {p} is not valid YAML: {_yaml_error(e)}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {p}: top level must be a mapping of sections")
        data = loaded
    data = _merge(data, _env_overrides(os.environ if environ is None else environ))
    return config_from_mapping(data)
