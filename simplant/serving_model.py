"""Serving performance of simulated vLLM pools (Llama-2-7B on V100), calibrated to Tables I-II.

A pool of TP degree ``tp`` runs continuous batching. One engine step is either a **prefill**
(one request's whole prompt, compute-bound: time ~ 1/f) or a **decode** step for every running
request (memory-bound: weights + KV cache read once per step, barely clock-dependent)::

    t_decode(B, K) = t_ovh + B*t_seq + t_comm(tp) + (W + K*kv)/(tp*BW*eta_mem)
                     + t_clk*f_max/f + B*2N/(tp*F(f))
    t_prefill(c)   = t_ovh + t_comm(tp) + W/(tp*BW*eta_mem) + t_clk*f_max/f
                     + (2N*c + 2*L*d*c^2)/(tp*F(f)),       F(f) = peak*eta_pf*min(f, f_max)/f_max

B running requests, K tokens in their KV cache, W weight bytes, N parameters, t_comm = 2L
all-reduces of ``allreduce_s * log2(tp)``. A pool admits a request only when its KV reserve
(context + generated tokens) fits the pool's KV cache (much larger at TP8: weights are split 8
ways) and fewer than ``max_num_seqs`` run; the rest wait in FIFO order (queueing delay).
:class:`PoolBank` simulates every pool of a rack in flat numpy arrays.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from simplant.paper_tables import TABLE_I, TABLE_II, TableI, TableII
from simplant.params import ServingParams

_GIB = float(1 << 30)


class ServingModel:
    """Scalar and vectorized step-time, latency and capacity formulas for one parameter set."""

    def __init__(self, params: ServingParams | None = None) -> None:
        self.p = params or ServingParams()

    # -- building blocks (all accept numpy arrays) ------------------------------------------
    def applied_clock_mhz(self, clock_mhz):
        return np.minimum(np.asarray(clock_mhz, dtype=float), self.p.hw_max_clock_mhz)

    def flops_per_s(self, tp, clock_mhz):
        p = self.p
        f = self.applied_clock_mhz(clock_mhz)
        return (
            np.asarray(tp)
            * p.peak_fp16_tflops
            * 1e12
            * p.prefill_flops_efficiency
            * f
            / p.hw_max_clock_mhz
        )

    def mem_bytes_per_s(self, tp):
        return np.asarray(tp) * self.p.hbm_bandwidth_gbs * 1e9 * self.p.mem_bw_efficiency

    def comm_s(self, tp):
        return 2.0 * self.p.n_layers * self.p.allreduce_s * np.log2(np.asarray(tp, dtype=float))

    def _fixed_step_s(self, tp, clock_mhz):
        p = self.p
        f = self.applied_clock_mhz(clock_mhz)
        return (
            p.step_overhead_s
            + self.comm_s(tp)
            + p.weight_bytes / self.mem_bytes_per_s(tp)
            + p.step_clock_s * p.hw_max_clock_mhz / f
        )

    def decode_step_s(self, tp, clock_mhz, batch, kv_tokens):
        """One decode step for ``batch`` running requests holding ``kv_tokens`` KV tokens."""
        p = self.p
        b = np.asarray(batch, dtype=float)
        return (
            self._fixed_step_s(tp, clock_mhz)
            + b * p.per_seq_step_s
            + np.asarray(kv_tokens, dtype=float) * p.kv_bytes_per_token / self.mem_bytes_per_s(tp)
            + b * 2.0 * p.model_params / self.flops_per_s(tp, clock_mhz)
        )

    def prefill_s(self, tp, clock_mhz, ctx_tokens):
        """The prefill step of one request (its first token comes out at its end)."""
        p = self.p
        c = np.asarray(ctx_tokens, dtype=float)
        flops = 2.0 * p.model_params * c + 2.0 * p.n_layers * p.d_model * c * c
        return self._fixed_step_s(tp, clock_mhz) + flops / self.flops_per_s(tp, clock_mhz)

    def prefill_pool_s(self, tp, clock_mhz, ctx_tokens):
        """Pool time of one prefill when prompts are batched up to ``max_num_batched_tokens``
        per step (at saturation): the step's fixed cost is shared by the batched prompts."""
        p = self.p
        c = np.asarray(ctx_tokens, dtype=float)
        flops = 2.0 * p.model_params * c + 2.0 * p.n_layers * p.d_model * c * c
        share = np.minimum(1.0, c / p.max_num_batched_tokens)
        return self._fixed_step_s(tp, clock_mhz) * share + flops / self.flops_per_s(tp, clock_mhz)

    def prefill_s_per_token(self, tp, clock_mhz) -> float:
        """Marginal prefill seconds per context token (linear part)."""
        return 2.0 * self.p.model_params / self.flops_per_s(tp, clock_mhz)

    def kv_capacity_tokens(self, tp: int) -> int:
        """KV-cache tokens of a pool: free memory of its GPUs after the weight shard."""
        p = self.p
        per_gpu = (
            p.gpu_memory_gib * _GIB * p.gpu_memory_utilization
            - p.weight_bytes / tp
            - p.activation_reserve_gib * _GIB
        )
        if per_gpu <= 0:
            raise ValueError(f"TP{tp}: the model does not fit in GPU memory")
        return int(tp * per_gpu // p.kv_bytes_per_token)

    def kv_reserve_tokens(self, ctx_tokens, gen_tokens):
        return np.asarray(ctx_tokens) + self.p.kv_reserve_gen_frac * np.asarray(gen_tokens)

    def max_batch(self, tp: int, ctx_tokens: float, gen_tokens: float) -> int:
        """Requests of this size that run at once (KV-cache and max_num_seqs limits)."""
        per_req = float(self.kv_reserve_tokens(ctx_tokens, gen_tokens))
        return max(1, min(self.p.max_num_seqs, int(self.kv_capacity_tokens(tp) // per_req)))

    # -- request-level helpers ----------------------------------------------------------------
    def request_latency_s(
        self, tp: int, clock_mhz: float, ctx_tokens: float, gen_tokens: float, batch_size: int = 1
    ) -> float:
        """End-to-end latency without queueing: prefill, then gen-1 decode steps in a batch of
        ``batch_size`` requests of the same size (mean KV occupancy ctx + gen/2)."""
        b = max(1, int(batch_size))
        steps = max(0.0, float(gen_tokens) - 1.0)
        kv = b * (float(ctx_tokens) + float(gen_tokens) / 2.0)
        return float(
            self.prefill_s(tp, clock_mhz, ctx_tokens)
            + steps * self.decode_step_s(tp, clock_mhz, b, kv)
        )

    def pool_seconds_per_request(
        self, tp: int, clock_mhz: float, ctx_tokens: float, gen_tokens: float, batch: int
    ) -> float:
        """Pool time one request costs at batch ``batch``: its prefill plus its share of steps."""
        kv = batch * (ctx_tokens + gen_tokens / 2.0)
        step = float(self.decode_step_s(tp, clock_mhz, batch, kv))
        return float(self.prefill_pool_s(tp, clock_mhz, ctx_tokens)) + max(0.0, gen_tokens - 1) * (
            step / batch
        )

    def capacity_requests_per_s(
        self, tp: int, clock_mhz: float, mean_ctx_tokens: float, mean_gen_tokens: float
    ) -> float:
        """Saturation throughput in requests/s for requests of the mean size."""
        b = self.max_batch(tp, mean_ctx_tokens, mean_gen_tokens)
        return 1.0 / self.pool_seconds_per_request(
            tp, clock_mhz, mean_ctx_tokens, mean_gen_tokens, b
        )

    def capacity_tokens_per_s(
        self, tp: int, clock_mhz: float, mean_ctx_tokens: float, mean_gen_tokens: float
    ) -> float:
        """Saturation throughput in total (context + generated) tokens/s, the paper's C_m unit."""
        r = self.capacity_requests_per_s(tp, clock_mhz, mean_ctx_tokens, mean_gen_tokens)
        return r * (mean_ctx_tokens + mean_gen_tokens)

    def utilization(
        self,
        tp: int,
        clock_mhz: float,
        request_rate_per_s: float,
        mean_ctx_tokens: float,
        mean_gen_tokens: float,
    ) -> float:
        """Expected busy fraction U of a pool (the U of P_GPU) at a Poisson request rate.

        A pool is busy while at least one request is in flight: U = 1 - exp(-rate * latency)
        (infinite-server approximation; Little's law gives the mean in flight), and 1 at or
        above capacity. :class:`PoolBank` measures the same quantity step by step.
        """
        if request_rate_per_s <= 0:
            return 0.0
        cap = self.capacity_requests_per_s(tp, clock_mhz, mean_ctx_tokens, mean_gen_tokens)
        if request_rate_per_s >= cap:
            return 1.0
        b_max = self.max_batch(tp, mean_ctx_tokens, mean_gen_tokens)
        lat = self.request_latency_s(tp, clock_mhz, mean_ctx_tokens, mean_gen_tokens, 1)
        in_flight = min(float(b_max), request_rate_per_s * lat)
        b = max(1, round(in_flight))
        lat = self.request_latency_s(tp, clock_mhz, mean_ctx_tokens, mean_gen_tokens, b)
        return float(1.0 - math.exp(-request_rate_per_s * lat))


# -- calibration ---------------------------------------------------------------------------------
_FIT_FIELDS = (
    "prefill_flops_efficiency",
    "step_overhead_s",
    "step_clock_s",
    "allreduce_s",
)


@dataclass(frozen=True)
class ServingFitReport:
    table_ii_latency_s: np.ndarray  # (clocks, 3) modelled, TP2 batch 1
    table_ii_residual_s: np.ndarray  # modelled - measured
    table_i_ratio: np.ndarray  # (rows, 2) measured latency ratios TP4/TP2, TP8/TP2
    table_i_ratio_model: np.ndarray  # (2,) modelled ratios for the Table I job

    @property
    def table_ii_rel_err(self) -> np.ndarray:
        return self.table_ii_residual_s / (self.table_ii_latency_s - self.table_ii_residual_s)

    @property
    def table_ii_rmse_s(self) -> float:
        return float(np.sqrt(np.mean(self.table_ii_residual_s**2)))

    @property
    def table_ii_max_rel_err(self) -> float:
        return float(np.max(np.abs(self.table_ii_rel_err)))

    @property
    def table_i_ratio_err(self) -> np.ndarray:
        """Modelled minus mean measured ratio (TP4/TP2, TP8/TP2)."""
        return self.table_i_ratio_model - self.table_i_ratio.mean(axis=0)


def _table_ii_jobs(p: ServingParams, t2: TableII) -> tuple[np.ndarray, int]:
    gen = p.calib_gen_tokens
    ctx = np.array([n - gen for n in t2.total_tokens], dtype=float)
    if np.any(ctx < 1):
        raise ValueError("calib_gen_tokens exceeds a Table II token count")
    return ctx, gen


def serving_fit_report(
    p: ServingParams, table_i: TableI = TABLE_I, table_ii: TableII = TABLE_II
) -> ServingFitReport:
    m = ServingModel(p)
    ctx, gen = _table_ii_jobs(p, table_ii)
    lat = np.array(
        [[m.request_latency_s(table_ii.tp, f, c, gen, 1) for c in ctx] for f in table_ii.clocks_mhz]
    )
    meas = table_ii.latency_s
    ratios = np.stack(
        [
            table_i.latency_s[:, 1] / table_i.latency_s[:, 0],
            table_i.latency_s[:, 2] / table_i.latency_s[:, 0],
        ],
        axis=1,
    )
    c1, g1 = p.table_i_ctx_tokens, p.table_i_gen_tokens
    f_ref = p.hw_max_clock_mhz
    l2, l4, l8 = (m.request_latency_s(tp, f_ref, c1, g1, 1) for tp in (2, 4, 8))
    return ServingFitReport(
        table_ii_latency_s=lat,
        table_ii_residual_s=lat - meas,
        table_i_ratio=ratios,
        table_i_ratio_model=np.array([l4 / l2, l8 / l2]),
    )


def fit_serving_params(
    base: ServingParams | None = None,
    table_i: TableI = TABLE_I,
    table_ii: TableII = TABLE_II,
    table_i_weight: float = 3.0,
) -> tuple[ServingParams, ServingFitReport]:
    """Least-squares fit of the efficiencies and per-step times to Table II's TP2 latencies
    (relative error, 15 rows) and Table I's mean TP4/TP2 and TP8/TP2 latency ratios."""
    base = base or ServingParams()
    ctx, gen = _table_ii_jobs(base, table_ii)
    meas = table_ii.latency_s
    ratios = np.stack(
        [
            table_i.latency_s[:, 1] / table_i.latency_s[:, 0],
            table_i.latency_s[:, 2] / table_i.latency_s[:, 0],
        ],
        axis=1,
    ).mean(axis=0)
    scale = np.array([1.0, 1e-2, 1e-3, 1e-5])

    def params_of(x: np.ndarray) -> ServingParams:
        return base.model_copy(update=dict(zip(_FIT_FIELDS, (x * scale).tolist(), strict=True)))

    f_col = table_ii.clocks_mhz[:, None]

    def resid(x: np.ndarray) -> np.ndarray:
        m = ServingModel(params_of(x))
        lat = m.prefill_s(table_ii.tp, f_col, ctx[None, :]) + (gen - 1) * m.decode_step_s(
            table_ii.tp, f_col, 1, ctx[None, :] + gen / 2.0
        )
        r2 = ((lat - meas) / meas).ravel()
        c1, g1 = base.table_i_ctx_tokens, base.table_i_gen_tokens
        f_ref = base.hw_max_clock_mhz
        l2, l4, l8 = (m.request_latency_s(tp, f_ref, c1, g1, 1) for tp in (2, 4, 8))
        r1 = table_i_weight * (np.array([l4 / l2, l8 / l2]) - ratios)
        return np.r_[r2, r1]

    x0 = np.array([getattr(base, k) for k in _FIT_FIELDS]) / scale
    lo = np.array([0.02, 0.0, 0.0, 0.0]) / scale
    hi = np.array([1.0, 0.2, 0.05, 1e-3]) / scale
    x0 = np.clip(x0, lo * 1.0001 + 1e-12, hi * 0.9999)
    sol = least_squares(resid, x0, bounds=(lo, hi), method="trf")
    fitted = params_of(sol.x)
    return fitted, serving_fit_report(fitted, table_i, table_ii)


# -- multi-pool simulator ------------------------------------------------------------------------
@dataclass(slots=True)
class StepResult:
    """What :meth:`PoolBank.advance` did over [now_s, now_s + dt_s).

    Per finished job (arrays aligned): ``job_ids``, ``pool_idx``, ``latency_s`` (arrival to last
    token), ``ttft_s`` (arrival to first token), ``finish_s`` (absolute). Per pool slot: busy
    fraction ``utilization`` (the U of P_GPU), ``running``/``waiting`` counts after the step and
    ``tokens`` processed (prompt tokens prefilled + tokens generated).
    """

    job_ids: np.ndarray
    pool_idx: np.ndarray
    latency_s: np.ndarray
    ttft_s: np.ndarray
    finish_s: np.ndarray
    utilization: np.ndarray
    running: np.ndarray
    waiting: np.ndarray
    tokens: np.ndarray


def _seg_cumsum(x: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Inclusive cumulative sum restarting where ``first`` is True (x >= 0, grouped input)."""
    c = np.cumsum(x)
    excl = c - x
    return c - np.maximum.accumulate(np.where(first, excl, 0.0))


# waiting-queue columns: pool, job id, arrival, ctx, gen, KV reserve, priority
_WP, _WJ, _WA, _WC, _WG, _WR, _WQ = range(7)
_PENDING_COLS = 6  # admitted since the last step: pool, id, arrival, ctx, gen, priority
# running-job columns: pool, job id, arrival, ctx + gen, KV reserve, finish step, first token
_RP, _RJ, _RA, _RT, _RR, _RS, _RF = range(7)


class PoolBank:
    """All vLLM pools of a rack in flat numpy arrays, advanced in fixed time steps.

    Per step each pool admits its waiting jobs in arrival order (FCFS, head-of-line blocking;
    lower ``priority`` first when jobs carry one, as vLLM's ``--scheduling-policy priority``)
    while their KV reserve fits its cache and fewer than ``max_num_seqs`` run, prefills them in
    that order (prompts share an engine step up to ``max_num_batched_tokens``; decodes stall
    meanwhile, as in vLLM without chunked prefill), and decodes for the rest of the interval.
    Work that overruns the interval carries over (``busy_until``): overload shows up as queueing
    delay, never as extra throughput. Jobs are simulated in whichever pool holds them, active or
    not.

    Every running job of a pool advances one token per decode step, so each pool keeps a step
    counter ``S`` and each job the counter value at which it finishes: a step is O(pools) plus
    O(jobs) comparisons, and per-job work only for jobs that start or finish.
    """

    def __init__(self, model: ServingModel, max_pools: int, capacity_jobs: int = 4096) -> None:
        if max_pools < 1:
            raise ValueError("max_pools must be >= 1")
        self.model = model
        p = model.p
        self.n_pools = n = int(max_pools)
        self._fmax = p.hw_max_clock_mhz
        self._clk_s = p.step_clock_s * p.hw_max_clock_mhz
        self._max_seqs = float(p.max_num_seqs)
        self._mbt = float(p.max_num_batched_tokens)
        self._gen_frac = p.kv_reserve_gen_frac
        self._flop_tok = 2.0 * p.model_params
        self._flop_ctx2 = 2.0 * p.n_layers * p.d_model
        self._per_seq = p.per_seq_step_s
        self.tp = np.zeros(n, dtype=np.int64)
        self.active = np.zeros(n, dtype=bool)
        self.kv_cap = np.zeros(n)
        self._fixed_a = np.zeros(n)  # clock-independent seconds per engine step
        self._flops_g = np.ones(n)  # FLOP/s per MHz of applied clock
        self._kv_s = np.zeros(n)  # seconds per KV-cache token read per decode step
        self.busy_until = np.zeros(n)
        self._s = np.zeros(n)  # decode steps done by each pool (the step counter S)
        self._n_run = np.zeros(n)  # running jobs per pool
        self._used = np.zeros(n)  # KV reserve held by running jobs (tokens)
        self._sum_tot = np.zeros(n)  # sum of ctx + gen over running jobs
        self._sum_s = np.zeros(n)  # sum of finish-step targets over running jobs
        self._n_in = [0] * n
        self._active = [False] * n
        self._pending = array("d")  # admitted since the last step (_PENDING_COLS per job)
        self._prioritized = False  # a job with a nonzero priority was ever admitted
        cap = max(16, int(capacity_jobs))
        self._w = np.zeros((cap, 7))  # waiting, FIFO per pool (and priority)
        self._nw = 0
        self._r = np.zeros((cap, 7))  # running, unordered
        self._rp = np.zeros(cap, dtype=np.int64)  # running pool index (int copy of _RP)
        self._nr = 0
        self._empty_i = np.zeros(0, dtype=np.int64)
        self._empty_f = np.zeros(0)

    # -- configuration ---------------------------------------------------------------------
    def set_pool(self, pool_idx: int, tp: int, active: bool) -> None:
        """(Re)configure a slot. Changing the TP degree of a slot needs it empty; an inactive
        slot gets no new jobs but finishes those it holds (draining)."""
        i = int(pool_idx)
        if not 0 <= i < self.n_pools:
            raise IndexError(f"pool index {i} outside [0, {self.n_pools})")
        if self._n_in[i] and int(tp) != int(self.tp[i]):
            raise ValueError(
                f"pool {i} still has {self._n_in[i]} jobs in flight; drain it before changing "
                f"its TP degree from {self.tp[i]} to {tp}"
            )
        m, p = self.model, self.model.p
        tp = int(tp)
        self.tp[i] = tp
        self.active[i] = bool(active)
        self._active[i] = bool(active)
        self.kv_cap[i] = m.kv_capacity_tokens(tp)
        self._fixed_a[i] = (
            p.step_overhead_s + float(m.comm_s(tp)) + p.weight_bytes / float(m.mem_bytes_per_s(tp))
        )
        self._flops_g[i] = float(m.flops_per_s(tp, self._fmax)) / self._fmax
        self._kv_s[i] = p.kv_bytes_per_token / float(m.mem_bytes_per_s(tp))

    def in_flight(self, pool_idx: int) -> int:
        """Jobs admitted to a pool and not finished (waiting + running)."""
        return self._n_in[int(pool_idx)]

    def tokens_left(self) -> tuple[np.ndarray, np.ndarray]:
        """The running jobs' ids and the tokens each has still to generate (after the last
        :meth:`advance`; a job admitted in it whose first token is still to come counts all
        its tokens). Waiting jobs are not listed."""
        nr = self._nr
        r = self._r[:nr]
        left = r[:, _RS] - self._s[self._rp[:nr]]
        return r[:, _RJ].astype(np.int64), np.maximum(left, 0.0)

    def admit(
        self,
        pool_idx: int,
        job_id: int,
        now_s: float,
        ctx_tokens: int,
        gen_tokens: int,
        priority: float = 0.0,
    ) -> None:
        """Queue a job arriving at ``now_s`` on an active pool.

        Admit in arrival order. A pool's waiting jobs start in order of ``priority`` (lower
        first, vLLM's ``--scheduling-policy priority``), in arrival order among equal
        priorities; all 0 is vLLM's default FCFS. A job is eligible from ``now_s`` on; a request
        larger than the pool's whole KV cache is clamped to it and runs alone.
        """
        i = int(pool_idx)
        if not 0 <= i < self.n_pools or not self._active[i]:
            raise ValueError(f"pool {i} is not an active pool")
        self._pending.extend((i, job_id, now_s, ctx_tokens, gen_tokens, priority))
        self._prioritized = self._prioritized or priority != 0.0
        self._n_in[i] += 1

    def admit_many(
        self,
        pool_idx: np.ndarray | int,
        job_ids: np.ndarray,
        arrival_s: np.ndarray,
        ctx_tokens: np.ndarray,
        gen_tokens: np.ndarray,
        priority: np.ndarray | None = None,
    ) -> None:
        """:meth:`admit` for many jobs at once, in array order (same queue as per-job calls).

        ``job_ids``, ``arrival_s`` (each job's eligibility time, s), ``ctx_tokens``,
        ``gen_tokens`` and ``priority`` (None: all 0) are aligned 1-D arrays; ``pool_idx`` is
        one pool for all or an aligned integer array. Every pool must be active; nothing is
        queued otherwise.
        """
        if priority is None:
            priority = np.zeros(np.shape(job_ids))
        cols = [
            np.asarray(c, dtype=float)
            for c in (job_ids, arrival_s, ctx_tokens, gen_tokens, priority)
        ]
        k = cols[0].shape[0] if cols[0].ndim == 1 else -1
        if k < 0 or any(c.shape != (k,) for c in cols):
            raise ValueError("admit_many needs aligned 1-D arrays of one length")
        if np.ndim(pool_idx) == 0:
            i = int(pool_idx)
            if i != pool_idx:
                raise ValueError("pool indices must be integers")
            if not 0 <= i < self.n_pools or not self._active[i]:
                raise ValueError(f"pool {i} is not an active pool")
            if k == 0:
                return
            block = np.empty((k, _PENDING_COLS))
            block[:, 0] = i
            self._n_in[i] += k
        else:
            p = np.asarray(pool_idx)
            if p.shape != (k,):
                raise ValueError("admit_many needs aligned 1-D arrays of one length")
            if k == 0:
                return
            pi = p.astype(np.int64)
            if p.dtype.kind not in "iu" and not np.array_equal(pi, p):
                raise ValueError("pool indices must be integers")
            n = self.n_pools
            cnt = np.bincount(pi - pi.min(), minlength=1)  # also fine for negative indices
            lo = int(pi.min())
            if lo < 0 or lo + cnt.size > n or bool(cnt[~self.active[lo : lo + cnt.size]].any()):
                bad = pi[(pi < 0) | (pi >= n)]
                if bad.size == 0:
                    bad = pi[~self.active[pi]]
                raise ValueError(f"pool {int(bad[0])} is not an active pool")
            block = np.empty((k, _PENDING_COLS))
            block[:, 0] = pi
            n_in = self._n_in
            for j, c in enumerate(cnt.tolist(), start=lo):
                n_in[j] += c
        for j, c in enumerate(cols, start=1):
            block[:, j] = c
        self._prioritized = self._prioritized or bool(np.any(cols[4]))
        self._pending.frombytes(block.tobytes())

    def _take_pending(self) -> None:
        """Move the jobs admitted since the last step into the waiting queue (vectorized)."""
        new = np.frombuffer(self._pending, dtype=float).reshape(-1, _PENDING_COLS).copy()
        self._pending = array("d")
        k = new.shape[0]
        need = self._nw + k
        if need > self._w.shape[0]:
            self._w = np.concatenate([self._w, np.zeros((need, 7))])
        ctx = np.maximum(1.0, new[:, 3])
        gen = np.maximum(1.0, new[:, 4])
        w = self._w[self._nw : need]
        w[:, :3] = new[:, :3]
        w[:, _WC] = ctx
        w[:, _WG] = gen
        w[:, _WR] = np.minimum(ctx + self._gen_frac * gen, self.kv_cap[new[:, 0].astype(np.int64)])
        w[:, _WQ] = new[:, 5]
        self._nw = need

    # -- simulation --------------------------------------------------------------------------
    def advance(self, now_s: float, dt_s: float, clock_mhz: np.ndarray) -> StepResult:
        """Simulate [now_s, now_s + dt_s) at per-pool applied clocks ``clock_mhz`` (MHz)."""
        n = self.n_pools
        t_end = now_s + dt_s
        f = np.minimum(np.maximum(clock_mhz, 1.0), self._fmax)
        fixed = self._fixed_a + self._clk_s / f
        flops = self._flops_g * f
        t0 = np.maximum(now_s, self.busy_until)
        nr = self._nr
        n_old = self._n_run
        n_run = n_old
        pf_busy = tokens = None
        new_gen_left = None
        if self._pending:
            self._take_pending()
        nw = self._nw
        waiting = None
        k = 0
        if nw:
            w = self._w[:nw]
            if self._prioritized:  # by pool, then priority; stable: FCFS among equals
                order = np.lexsort((w[:, _WQ], w[:, _WP]))
            else:
                order = np.argsort(w[:, _WP], kind="stable")
            ws = w.take(order, axis=0)
            wp = ws[:, _WP].astype(np.int64)
            cnt = np.bincount(wp, minlength=n)
            eligible = ws[:, _WA] < t_end
            res = ws[:, _WR]
            free = self.kv_cap - self._used
            room = self._max_seqs - n_old
            seqs_fit = bool((cnt <= room).all())
            if (
                seqs_fit
                and bool(eligible.all())
                and bool((np.bincount(wp, res, minlength=n) <= free + 1e-6).all())
            ):
                adm = None  # everything waiting fits: admit all
                k = nw
            else:
                first = np.empty(nw, dtype=bool)
                first[0] = True
                np.not_equal(wp[1:], wp[:-1], out=first[1:])
                r_el = np.where(eligible, res, 1e30)
                adm = _seg_cumsum(r_el, first) <= free[wp] + 1e-6
                if not seqs_fit:
                    adm &= _seg_cumsum(np.ones(nw), first) <= room[wp]
                k = int(np.count_nonzero(adm))
            if k:
                idx_adm = None if adm is None else np.flatnonzero(adm)
                a = ws if idx_adm is None else ws.take(idx_adm, axis=0)
                ap = wp if idx_adm is None else wp[idx_adm]
                first_a = np.empty(k, dtype=bool)
                first_a[0] = True
                np.not_equal(ap[1:], ap[:-1], out=first_a[1:])
                c = a[:, _WC]
                own = (self._flop_tok * c + self._flop_ctx2 * c * c) / flops[ap]
                fx = fixed[ap]
                cost = _seg_cumsum(own, first_a) + fx * np.ceil(_seg_cumsum(c, first_a) / self._mbt)
                t_first = np.maximum(a[:, _WA] + own + fx, t0[ap] + cost)
                c_pool = np.bincount(ap, c, minlength=n)
                n_adm = np.bincount(ap, minlength=n)
                pf_busy = np.bincount(ap, own, minlength=n) + fixed * np.ceil(c_pool / self._mbt)
                tokens = c_pool + n_adm
                n_run = n_old + n_adm
                tot = c + a[:, _WG]
                new_gen_left = a[:, _WG] - 1.0
                self._sum_tot = self._sum_tot + np.bincount(ap, tot, minlength=n)
                self._used = self._used + np.bincount(ap, a[:, _WR], minlength=n)
                need = nr + k
                if need > self._r.shape[0]:
                    grow = max(need, 2 * self._r.shape[0])
                    r_new = np.zeros((grow, 7))
                    r_new[:nr] = self._r[:nr]
                    rp_new = np.zeros(grow, dtype=np.int64)
                    rp_new[:nr] = self._rp[:nr]
                    self._r, self._rp = r_new, rp_new
                blk = self._r[nr:need]
                blk[:, :3] = a[:, :3]
                blk[:, _RT] = tot
                blk[:, _RR] = a[:, _WR]
                blk[:, _RF] = t_first
                self._rp[nr:need] = ap
                if adm is None:
                    self._nw = 0
                    waiting = np.zeros(n, dtype=np.int64)
                else:
                    rest = ws.take(np.flatnonzero(~adm), axis=0)
                    self._nw = rest.shape[0]
                    self._w[: self._nw] = rest
                    waiting = cnt - n_adm
            else:
                self._w[:nw] = ws
                waiting = cnt
        if waiting is None:
            waiting = np.zeros(n, dtype=np.int64)
        if pf_busy is None:
            pf_busy = np.zeros(n)
            tokens = np.zeros(n)
        nr_all = nr + k
        if nr_all == 0:
            e = self._empty_f
            return StepResult(
                self._empty_i, self._empty_i, e, e, e, np.zeros(n),
                np.zeros(n, dtype=np.int64), waiting, tokens,
            )  # fmt: skip

        # Decode for the rest of the interval: the interval's prefill work comes first (running
        # decodes stall meanwhile); a new job decodes from its first token on. Tokens in the KV
        # cache: sum(ctx + gen) - tokens still to generate.
        s_prev = self._s
        left_old = self._sum_s - n_old * s_prev
        kv = self._sum_tot - left_old
        if new_gen_left is not None:
            kv = kv - np.bincount(ap, new_gen_left, minlength=n)
        step = fixed + n_run * (self._per_seq + self._flop_tok / flops) + kv * self._kv_s
        pf_end = t0 + pf_busy
        n_steps = np.maximum(0.0, t_end - pf_end) / step
        s_new = s_prev + n_steps
        dec_tok = n_steps * n_run
        if k:
            # finish step of the new jobs; one with nothing left ends at its first token
            pe, st = pf_end[ap], step[ap]
            start = np.where(new_gen_left > 0, np.maximum(pe, t_first), t_first)
            off = (start - pe) / st
            target = s_prev[ap] + off + new_gen_left
            self._r[nr:nr_all, _RS] = target
            self._sum_s = self._sum_s + np.bincount(ap, target, minlength=n)
            dec_tok = dec_tok - np.bincount(
                ap, np.minimum(np.maximum(off, 0.0), n_steps[ap]), minlength=n
            )
            nr = self._nr = nr_all
        r = self._r[:nr]
        rp = self._rp[:nr]
        cand = r[:, _RS] <= s_new[rp] + 1e-9
        n_cand = int(np.count_nonzero(cand))
        done_cnt = None
        if n_cand:
            ic = np.flatnonzero(cand)
            cp = rp[ic]
            tg = r[ic, _RS]
            fin = pf_end[cp] + (tg - s_prev[cp]) * step[cp]
            fin = np.maximum(fin, r[ic, _RF])
            ok = fin <= t_end + 1e-9
            if not ok.all():
                ic, cp, tg, fin = ic[ok], cp[ok], tg[ok], fin[ok]
            n_done = ic.size
        else:
            n_done = 0
        if n_done:
            d = r.take(ic, axis=0)
            last = np.zeros(n)
            np.maximum.at(last, cp, fin)
            done_cnt = np.bincount(cp, minlength=n)
            self._n_in = (np.array(self._n_in) - done_cnt).tolist()
            self._used = self._used - np.bincount(cp, d[:, _RR], minlength=n)
            self._sum_tot = self._sum_tot - np.bincount(cp, d[:, _RT], minlength=n)
            self._sum_s = self._sum_s - np.bincount(cp, tg, minlength=n)
            dec_tok = dec_tok - np.bincount(cp, np.maximum(0.0, s_new[cp] - tg), minlength=n)
            remaining = n_run - done_cnt
            jid = d[:, _RJ].astype(np.int64)
            arr = d[:, _RA]
            ttft = d[:, _RF] - arr
            keep = np.ones(nr, dtype=bool)
            keep[ic] = False
            keep_i = np.flatnonzero(keep)
            m = keep_i.size
            self._r[:m] = r.take(keep_i, axis=0)
            self._rp[:m] = rp[keep_i]
            self._nr = m
        else:
            cp = jid = self._empty_i
            fin = arr = ttft = self._empty_f
            last = np.zeros(n)
            remaining = n_run
        self._n_run = remaining
        # Restart idle pools' step counters (keeps S small); their sums are zero then.
        self._s = s_new
        idle = remaining == 0
        if idle.any():
            for arr_ in (self._s, self._sum_s, self._sum_tot, self._used):
                arr_[idle] = 0.0
        self.busy_until = np.where(
            remaining > 0,
            np.maximum(t_end, pf_end),
            np.where(n_run > 0, np.maximum(last, pf_end), self.busy_until),
        )
        busy = np.maximum(np.minimum(self.busy_until, t_end) - np.minimum(t0, t_end), 0.0)
        busy[n_run == 0] = 0.0
        return StepResult(
            job_ids=jid,
            pool_idx=cp,
            latency_s=fin - arr,
            ttft_s=ttft,
            finish_s=fin,
            utilization=np.minimum(1.0, busy / dt_s),
            running=remaining.astype(np.int64),
            waiting=waiting,
            tokens=tokens + np.maximum(0.0, dec_tok),
        )
