"""The live daemon process: the daemon on composed adapters, plus what runs beside it.

:class:`LiveRuntime` owns the start and stop of everything that runs in the background (the
API's lifespan calls :meth:`LiveRuntime.start` / :meth:`LiveRuntime.stop`):

* the :class:`~daemon.core.service.Daemon` (its layer loops);
* with simulated GPUs or cooling, a :class:`WorldStepper` advancing the simulated rack in wall
  time (in a dry run it also plays the clients: Poisson arrivals through the daemon's job path);
* live, the OpenAI-compatible proxy (``daemon.proxy``) on ``proxy.host:proxy.port``, routing
  through the daemon's job path (:class:`DaemonJobRouter`).

Stop order: proxy, stepper, daemon (``Daemon.stop``: loops cancelled, clocks reset, cooling to its
safe setpoint), then the adapters (serving pools stopped, the cooling unit's and the GPUs' saved
controls restored). A failure during start undoes what already started before it re-raises.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapters.serving.base import PoolState
from daemon.classify.confusion import measured_confusion, sample_predicted
from daemon.classify.reclassify import outgrown_class
from daemon.compose import Composition, StartupError
from daemon.config import CoolserveConfig
from daemon.core.demand import DemandHistory
from daemon.core.job_path import NoPoolAvailable as CoreNoPool
from daemon.core.policy import Policy
from daemon.core.service import Daemon, ForecastFn
from daemon.job_classes import JobClass, combine_class, generated_class
from daemon.metrics import Metrics, MetricsDecisionLog
from daemon.profile import Profile, profile_for_config

log = logging.getLogger("coolserve.live")


# --- the proxy's router over the daemon's job path --------------------------------------------
class DaemonJobRouter:
    """``daemon.proxy.JobRouter`` backed by :attr:`Daemon.jobs` (Algorithm 1 + DVFS + arbiter).

    The proxy's string job ids map to the job path's integer ids. Finished jobs feed the demand
    history (forecaster) and the serving backend's in-flight count (drains wait on it). A pool
    the proxy could not reach (``exclude``) leaves dispatch for ``exclude_for_s`` seconds and
    comes back then if the backend still reports it ready (a crash is the backend's to report:
    ``PoolSwitcher.on_pool_state``).
    """

    def __init__(
        self,
        daemon: Daemon,
        exclude_for_s: float = 5.0,
        now_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.daemon = daemon
        self._ids: dict[str, int] = {}
        self._next = itertools.count(1)
        self._exclude_for_s = exclude_for_s
        self._now_s = now_s
        self._excluded_until: dict[str, float] = {}

    def _readmit(self) -> None:
        """Excluded pools whose time is up and that the backend reports ready: routable again."""
        if not self._excluded_until:
            return
        now, jobs = self._now_s(), self.daemon.jobs
        for pid, until in list(self._excluded_until.items()):
            if now < until:
                continue
            del self._excluded_until[pid]
            st, pool = self._pool_status(pid), jobs.pools.get(pid)
            healthy = st is not None and st.state is PoolState.READY
            if healthy and pool is not None and not pool.ready and not pool.draining:
                jobs.set_ready(pid, self.daemon.clock.now_s())

    def _url(self, pool_id: str) -> str:
        for s in self.daemon.a.serving.pools():
            if s.spec.pool_id == pool_id:
                return s.base_url
        raise KeyError(pool_id)

    def _pool_status(self, pool_id: str):
        for s in self.daemon.a.serving.pools():
            if s.spec.pool_id == pool_id:
                return s
        return None

    def admit(self, job: Any) -> Any:
        from daemon.proxy.router import Admission, NoPoolAvailable

        self._readmit()
        d = self.daemon
        jc = combine_class(job.prompt_tokens, job.job_class, d.cfg.classes)
        jid = self._ids.get(job.job_id) or next(self._next)
        exclude = next(iter(sorted(job.exclude_pools)), None) if job.exclude_pools else None
        try:
            adm = d.jobs.admit(
                jid, jc, d.clock.now_s(), exclude=exclude, prompt_tokens=job.prompt_tokens
            )
        except CoreNoPool as e:
            raise NoPoolAvailable(str(e)) from None
        st = self._pool_status(adm.pool_id)
        if st is None:
            d.jobs.finish(jid, d.clock.now_s())
            raise NoPoolAvailable(f"pool {adm.pool_id} has no server")
        st.in_flight += 1
        self._ids[job.job_id] = jid
        prio = None if d.jobs.priority_mode == "fcfs" else adm.priority
        return Admission(job.job_id, adm.pool_id, st.base_url, jc, float(adm.clock_mhz), prio)

    def ready_pools(self) -> int:
        """Pools a new request could be dispatched to now (the proxy's readiness)."""
        self._readmit()
        return self.daemon.jobs.ready_pool_count()

    def first_token(self, job_id: str, now_s: float) -> None:
        return None

    def progress(self, job_id: str, generated_tokens: int) -> None:
        jid = self._ids.get(job_id)
        if jid is None:
            return
        d = self.daemon
        grown = generated_class(generated_tokens, d.cfg.classes)
        d.jobs.reclassify(jid, grown, d.clock.now_s())

    def finish(
        self, job_id: str, now_s: float, prompt_tokens: int, generated_tokens: int, ok: bool
    ) -> None:
        jid = self._ids.pop(job_id, None)
        if jid is None:
            return
        d = self.daemon
        now = d.clock.now_s()
        pool_id = d.jobs.job_pool(jid)
        d.jobs.finish(jid, now)
        if pool_id is not None and (st := self._pool_status(pool_id)) is not None:
            st.in_flight = max(0, st.in_flight - 1)
        if ok:
            d.observe_finished(now, float(prompt_tokens), float(generated_tokens))
            d.jobs.record_job(float(prompt_tokens), float(generated_tokens), now)

    def exclude(self, pool_id: str) -> None:
        """The proxy could not connect to the pool (its retry goes elsewhere): out of dispatch
        for ``exclude_for_s``."""
        if self.daemon.jobs.set_unready(pool_id):
            self._excluded_until[pool_id] = self._now_s() + self._exclude_for_s


# --- the simulated rack in wall time ----------------------------------------------------------
@dataclass
class SyntheticLoad:
    """Dry-run clients: Poisson arrivals, log-normal context and generated tokens."""

    rate_per_s: float = 2.0
    ctx_median_tokens: float = 400.0
    gen_median_tokens: float = 150.0
    sigma: float = 0.8
    max_tokens: int = 4096
    seed: int = 0


class WorldStepper:
    """Advances the simulated rack every ``dt_s`` of wall time; in a dry run, also the clients.

    With ``load`` (dry run, in-process serving): arrivals go through ``daemon.jobs.admit`` onto
    the simulated pools, finished jobs go back through ``jobs.finish`` / ``observe_finished``
    and into the request metrics. A job's generated-length class is drawn from ``confusion``
    (row-stochastic, true -> predicted: the configured classifier's measured confusion, as in
    ``coolserve simulate``); its known context length then gives its class (``combine_class``).
    ``confusion=None`` gives every job its true class (the oracle policy only). A job whose
    generated tokens pass its class's bound is reclassified while it runs, as the proxy does.
    """

    def __init__(
        self,
        daemon: Daemon,
        world: Any,
        metrics: Metrics,
        load: SyntheticLoad | None,
        dt_s: float = 1.0,
        confusion: np.ndarray | None = None,
    ) -> None:
        self.daemon = daemon
        self.world = world
        self.metrics = metrics
        self.load = load
        self.dt_s = dt_s
        self.confusion = confusion
        self._rng = np.random.default_rng(load.seed if load else 0)
        self._jobs: dict[int, tuple[str, JobClass, int, int]] = {}
        self._watch: dict[int, JobClass] = {}  # under-predicted jobs -> their true class
        self._ids = itertools.count(1)
        self.admitted = 0
        self.rejected = 0
        self.finished = 0
        self.reclassified = 0  # jobs whose class rose while they ran

    async def run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.dt_s)
            now = time.monotonic()
            dt = min(max(now - last, 1e-3), 5.0 * self.dt_s)
            last = now
            try:
                self.step(dt)
            except Exception:  # keep the rack simulated; the error is the log's
                log.exception("simulated rack step failed")

    def step(self, dt_s: float) -> None:
        if self.load is not None:
            self._arrivals(dt_s)
        res = self.world.step(dt_s)
        if self.load is not None:
            self._finished(res)
            if self._watch:
                self._raise_outgrown()

    def _arrivals(self, dt_s: float) -> None:
        ld, d = self.load, self.daemon
        assert ld is not None
        n = int(self._rng.poisson(ld.rate_per_s * dt_s))
        if not n:
            return
        ctx = np.clip(self._rng.lognormal(math.log(ld.ctx_median_tokens), ld.sigma, n), 1, None)
        gen = np.clip(self._rng.lognormal(math.log(ld.gen_median_tokens), ld.sigma, n), 1, None)
        serving = d.a.serving
        now = d.clock.now_s()
        for c, g in zip(ctx.astype(int), gen.astype(int), strict=True):
            c, g = min(int(c), ld.max_tokens), min(int(g), ld.max_tokens)
            true_gen = gen_cls = generated_class(g, d.cfg.classes)
            if self.confusion is not None:
                gen_cls = JobClass(sample_predicted(int(true_gen), self.confusion, self._rng))
            jc = combine_class(c, gen_cls, d.cfg.classes)
            j = next(self._ids)
            try:
                adm = d.jobs.admit(j, jc, now, prompt_tokens=c)
                serving.submit(adm.pool_id, j, self.world.now_s, c, g)
            except Exception as e:
                if d.jobs.job_pool(j) is not None:
                    d.jobs.finish(j, now)
                self.rejected += 1
                self.metrics.observe_request(jc.name, None, None, ok=False)
                log.debug("dry run: job rejected: %s", e)
                continue
            self._jobs[j] = (adm.pool_id, jc, c, g)
            true_cls = combine_class(c, true_gen, d.cfg.classes)
            if true_cls > jc:  # under-predicted: its class rises as it streams
                self._watch[j] = true_cls
            self.admitted += 1

    def _raise_outgrown(self) -> None:
        """Under-predicted jobs whose generated tokens passed their class's bound: the class
        those tokens imply and the clock it needs, as the proxy's reclassification does live."""
        d = self.daemon
        now = d.clock.now_s()
        ids, left = self.world.bank.tokens_left()
        for j, left_tokens in zip(ids.tolist(), left.tolist(), strict=True):
            true_cls = self._watch.get(j)
            info = self._jobs.get(j)
            if true_cls is None or info is None:
                continue
            pool_id, jc, c, g = info
            grown = outgrown_class(jc, int(g - left_tokens), d.cfg.classes)
            if grown > jc:
                d.jobs.reclassify(j, grown, now)
                self._jobs[j] = (pool_id, grown, c, g)
                self.reclassified += 1
            if grown >= true_cls:
                del self._watch[j]

    def _finished(self, res: Any) -> None:
        d = self.daemon
        ids = np.asarray(res.job_ids, dtype=np.int64)
        if not ids.size:
            return
        lat = np.asarray(res.latency_s, dtype=float)
        now = d.clock.now_s()
        ctx_sum = gen_sum = 0.0
        for j, lat_s in zip(ids.tolist(), lat.tolist(), strict=True):
            info = self._jobs.pop(j, None)
            self._watch.pop(j, None)
            if info is None:
                continue
            pool_id, jc, c, g = info
            d.a.serving.job_done(pool_id)  # type: ignore[attr-defined]
            d.jobs.finish(j, now)
            d.jobs.record_job(c, g, now)
            ctx_sum += c
            gen_sum += g
            self.finished += 1
            self.metrics.observe_request(jc.name, pool_id, lat_s, prompt_tokens=c)
        d.observe_finished(now, ctx_sum, gen_sum)


# --- the runtime ------------------------------------------------------------------------------
class LiveRuntime:
    """Everything one ``coolserve run`` process runs; see the module docstring.

    The daemon runs on ``composition.cfg`` (for a dry run, ``cfg`` with the adapters forced to
    sim); ``cfg`` is kept for the signature only. ``forecast`` defaults to the configured
    forecaster over the observed demand, ``classifier`` to ``cfg.classifier``.
    """

    def __init__(
        self,
        cfg: CoolserveConfig,
        policy: Policy,
        composition: Composition,
        *,
        dry_run: bool = False,
        load: SyntheticLoad | None = None,
        run_proxy: bool = True,
        decision_log_path: str | None = None,
        profile: Profile | None = None,
        stepper_dt_s: float = 1.0,
        metrics: Metrics | None = None,
        forecast: ForecastFn | None = None,
        classifier: Any = None,
        confusion: np.ndarray | None = None,
    ) -> None:
        """``confusion``: the dry run's classifier errors (true -> predicted generated-length
        class); default the configured classifier's measured confusion, none for the oracle."""
        self.cfg = composition.cfg
        # dvfs.profile_path, as simulate reads it (a bad file: ConfigError, before any I/O)
        self.profile = profile or profile_for_config(self.cfg)
        self.policy = policy
        self.composition = composition
        self.dry_run = dry_run
        self.metrics = metrics or Metrics(
            prompt_threshold_tokens=self.cfg.lanes.prompt_threshold_tokens
        )
        self.decisions = MetricsDecisionLog(self.metrics, decision_log_path)
        self.history = DemandHistory(step_s=600.0)
        self.daemon = Daemon(
            self.cfg,
            policy,
            composition.adapters,
            self.profile,
            forecast or self._default_forecast(),
            self.decisions,
            history=self.history,
        )
        self.metrics.attach(self.daemon)
        self.stepper: WorldStepper | None = None
        if composition.world is not None:
            if dry_run and confusion is None and not policy.oracle:
                confusion = measured_confusion(self.cfg.classifier)
            self.stepper = WorldStepper(
                self.daemon,
                composition.world,
                self.metrics,
                (load or SyntheticLoad()) if dry_run else None,
                dt_s=stepper_dt_s,
                confusion=None if policy.oracle else confusion,
            )
        self.run_proxy = run_proxy and not dry_run
        # the proxy's RequestClassifier; None: the configured one (cfg.classifier)
        self.classifier = classifier
        self.proxy_url: str | None = None
        self._proxy_app: Any = None
        self._proxy_server: Any = None
        self._stepper_task: asyncio.Task | None = None
        self.started_wall: float | None = None
        self.stopped = False
        self.start_error: BaseException | None = None
        self._start_task: asyncio.Task | None = None
        self._hurried = False  # a second stop signal: no waiting for requests in flight
        self.stop_summary: dict[str, Any] | None = None

    def _default_forecast(self) -> ForecastFn:
        """The configured forecaster (LSTM with fallbacks) over the observed demand history."""
        from daemon.core.forecast_source import HistoryForecaster

        return HistoryForecaster(self.cfg, self.history)

    # --- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Start the daemon, the rack stepper and the proxy; on failure undo and re-raise.
        A stop while this runs cancels it first (nothing starts after the fail-safe)."""
        self._start_task = asyncio.current_task()
        try:
            await self.daemon.start()
            self._check_pools()
            if self.stepper is not None:
                self._stepper_task = asyncio.create_task(self.stepper.run(), name="sim-rack")
            if self.run_proxy:
                await self._start_proxy()
        except BaseException as e:
            self.start_error = e
            await self.stop()
            raise
        finally:
            self._start_task = None  # started (or failed): a later stop cancels nothing
        self.started_wall = time.time()
        log.info("coolserve running (policy %s, adapters %s)", self.policy.name, self.names)

    def _check_pools(self) -> None:
        """No pool ready after start-up (every start failed, or none was planned): a clear
        start-up error."""
        if self.daemon.jobs.pools and any(p.ready for p in self.daemon.jobs.pools.values()):
            return
        failed = [
            d.reason for d in self.decisions.tail("switch", 50) if not d.feasible and d.reason
        ]
        states = [
            f"{s.spec.pool_id} {s.state.value}"
            + (f" ({s.last_error.splitlines()[0]})" if s.last_error else "")
            for s in self.composition.adapters.serving.pools()
            if s.state is PoolState.FAILED
        ]
        if not failed and not states:
            # none planned: the first window kept an empty mix (e.g. limits that leave no pool
            # within the thermal constraint); a daemon answering every request 503 is no start
            windows = self.decisions.tail("tp_window", 1)
            why = windows[-1].reason if windows else "no TP window ran"
            raise StartupError(
                "tp",
                f"no serving pool was planned at start-up ({why}); check the limits "
                f"(limits.gpu_max_c {self.cfg.limits.gpu_max_c:g} C) and tp.modes",
            )
        why = failed[-1].splitlines()[0] if failed else "; ".join(states)
        raise StartupError(
            f"serving.backend {self.composition.names['serving']}",
            f"no serving pool became ready: {why}",
        )

    async def _start_proxy(self) -> None:
        from daemon.proxy import create_app
        from daemon.proxy.server import ServerHandle

        p = self.cfg.proxy
        if self.classifier is None:  # the configured one (daemon.classify), else the length rule
            from daemon.proxy.classifier import classifier_from_config

            # loading a model (and, for a transformer, torch) takes up to seconds: off the loop
            # the daemon's layer loops already run on
            self.classifier = await asyncio.to_thread(
                classifier_from_config, self.cfg.classifier, self.cfg.classes, p.expected_gen_tokens
            )
        self._proxy_app = create_app(
            DaemonJobRouter(self.daemon, exclude_for_s=p.exclude_for_s),
            [self.cfg.serving.served_model_name],
            classifier=self.classifier,
            recorder=self.metrics.observe_record,
            config=p,
            honor_client_priority=self.cfg.priority.honor_client_priority,
        )
        try:
            self._proxy_server = await ServerHandle(
                self._proxy_app, p.host, p.port, drain_timeout_s=p.drain_timeout_s
            ).start()
        except OSError as e:
            raise StartupError("proxy", f"cannot listen on {p.host}:{p.port}: {e.strerror}") from e
        self.proxy_url = self._proxy_server.url

    def hurry(self) -> None:
        """Stop without waiting for the proxy's requests in flight (a second signal)."""
        self._hurried = True
        if self._proxy_server is not None:
            self._proxy_server.hurry()

    async def stop(self) -> dict[str, Any]:
        """Stop everything (idempotent); returns what was restored and what failed."""
        if self.stopped:
            return self.stop_summary or {}
        self.stopped = True
        errors: list[str] = []
        starting = self._start_task
        if starting is not None and not starting.done() and starting is not asyncio.current_task():
            starting.cancel()  # e.g. a second signal while vLLM loads: uvicorn's force exit
            with contextlib.suppress(asyncio.CancelledError, Exception):  # skips the lifespan's
                await starting
        if self._proxy_server is not None:
            # graceful: no new connections, the requests in flight finish on the pools (which
            # stay up until below) for up to proxy.drain_timeout_s, or until hurry()
            with contextlib.suppress(Exception):
                await self._proxy_server.stop(force=self._hurried)
        if self._proxy_app is not None:
            with contextlib.suppress(Exception):
                await self._proxy_app.shutdown()
        close = getattr(self.classifier, "close", None)
        if close is not None:
            with contextlib.suppress(Exception):
                close()
        if self._stepper_task is not None:
            self._stepper_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._stepper_task
        try:
            await self.daemon.stop()  # fail-safe: clocks reset, cooling to its safe setpoint
        except Exception as e:  # Daemon.stop should not raise; restore anyway
            errors.append(f"daemon stop: {e}")
            self.daemon.fail_safe(f"stop failed: {e}")
        clocks: dict[int, int] = {}
        settle = getattr(self.composition.adapters.gpu, "settle", None)
        if settle is not None and not settle():  # background GPU I/O: resets applied, fresh
            errors.append("GPUs: clock resets or readings did not finish within 10 s at stop")
        for g in self.composition.adapters.gpu.gpus():
            try:
                c = int(g.read().graphics_clock_mhz)
            except Exception:
                continue
            clocks[c] = clocks.get(c, 0) + 1
        safety = self.decisions.last("safety")
        if safety is not None:
            errors.extend(safety.output.get("errors", []))
        errors.extend(await self.composition.aclose())
        self.decisions.close()
        self.stop_summary = {
            "stopped": True,
            "gpus_reset": len(self.composition.adapters.gpu.gpus()),
            # graphics clock (MHz) -> GPUs at it, read after the reset (before adapters close)
            "gpu_clocks_after_reset_mhz": clocks,
            "cooling_safe_setpoint": {
                "supply_c": self.cfg.limits.supply_min_c,
                "airflow_m3s": self.cfg.limits.airflow_max_m3s,
            },
            "errors": errors,
        }
        return self.stop_summary

    # --- read-only views for the API -----------------------------------------------------
    @property
    def names(self) -> dict[str, str]:
        return dict(self.composition.names)

    def uptime_s(self) -> float | None:
        return None if self.started_wall is None else time.time() - self.started_wall
