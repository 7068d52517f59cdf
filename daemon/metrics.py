"""Prometheus metrics of the live daemon: prefix ``coolserve_``, base units (W, J, °C, Hz, m³/s, s).

Two kinds of series (``docs/operations.md`` lists every one with its DCGM equivalent):

* read on scrape by :class:`DaemonCollector` from the daemon and its adapters (GPU power,
  temperature, clock, energy; cooling temperatures, airflow, power; pools, active servers, safe
  mode, decision counts). Nothing is cached: a scrape costs one ``read()`` per GPU and one
  cooling-unit read. A failed read drops that series for the scrape and counts
  ``coolserve_telemetry_errors_total{source}``.
* observed as events happen: ``coolserve_decision_seconds{layer}`` (solver time of each logged
  decision, through :class:`MetricsDecisionLog`), ``coolserve_requests_total{class,pool}`` and
  ``coolserve_request_latency_seconds{class}`` and
  ``coolserve_request_latency_by_prompt_seconds{prompt}`` (short / long: prompt tokens below or at
  least the lanes' threshold, lanes on or off) for each finished request, from the proxy's
  recorder or the dry run's driver.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Histogram,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from daemon.controllers.prompt_lanes import prompt_lane
from daemon.core.decision_log import Decision, DecisionLog

if TYPE_CHECKING:
    from daemon.core.service import Daemon
    from daemon.proxy.records import RequestRecord

log = logging.getLogger("coolserve.metrics")

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
PREFIX = "coolserve_"
DECISION_BUCKETS_S = (1e-4, 5e-4, 1e-3, 5e-3, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 60.0)
LATENCY_BUCKETS_S = (0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0, 320.0)
# time to first token resolves tens of ms (vLLM's own TTFT buckets start at 1 ms)
TTFT_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0)


class Metrics:
    """The registry of one daemon process, with the event-driven series."""

    def __init__(
        self, registry: CollectorRegistry | None = None, prompt_threshold_tokens: int = 1024
    ) -> None:
        disable_created_metrics()  # no *_created series: dashboards use rate() of the totals
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "coolserve_requests",
            "Finished requests by job class and pool",
            ["class", "pool"],
            registry=r,
        )
        self.request_failures = Counter(
            "coolserve_request_failures",
            "Requests that did not complete (error, disconnect, no pool); not the ones a pool "
            "refused as invalid (coolserve_request_rejected_total)",
            ["pool"],
            registry=r,
        )
        self.request_rejected = Counter(
            "coolserve_request_rejected",
            "Requests a pool refused as the client's error (HTTP 4xx passed back, e.g. a prompt "
            "past the context length)",
            ["pool"],
            registry=r,
        )
        self.request_latency = Histogram(
            "coolserve_request_latency_seconds",
            "End-to-end request latency (arrival to last token) by job class",
            ["class"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.request_ttft = Histogram(
            "coolserve_request_ttft_seconds",
            "Time to first token (arrival to the first streamed event) by job class; streamed "
            "proxied requests only",
            ["class"],
            buckets=TTFT_BUCKETS_S,
            registry=r,
        )
        self.prompt_threshold_tokens = prompt_threshold_tokens
        self.request_latency_by_prompt = Histogram(
            "coolserve_request_latency_by_prompt_seconds",
            "End-to-end request latency by prompt length (short / long at the lanes' threshold)",
            ["prompt"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.decision_seconds = Histogram(
            "coolserve_decision_seconds",
            "Solver time of each decision, by layer",
            ["layer"],
            buckets=DECISION_BUCKETS_S,
            registry=r,
        )
        # adapter reads that failed during a scrape, by source; exposed by the collector after
        # its reads, so a scrape already counts its own failures
        self.telemetry_errors: dict[str, int] = {}
        self._collector: DaemonCollector | None = None

    def attach(self, daemon: Daemon) -> None:
        """Read the daemon's state on every scrape (once per registry)."""
        if self._collector is not None:
            self.registry.unregister(self._collector)
        self._collector = DaemonCollector(daemon, self)
        self.registry.register(self._collector)

    def observe_request(
        self,
        job_class: str | None,
        pool: str | None,
        latency_s: float | None,
        ok: bool = True,
        prompt_tokens: int | None = None,
        ttft_s: float | None = None,
        client_error: bool = False,
    ) -> None:
        """One finished request. ``ttft_s`` only for a streamed one (a whole response's first
        byte is its last); ``client_error``: a failure the pool answered with a 4xx."""
        pool = pool or "none"
        if not ok:
            (self.request_rejected if client_error else self.request_failures).labels(pool).inc()
            return
        cls = job_class or "unknown"
        self.requests.labels(cls, pool).inc()
        if ttft_s is not None:
            self.request_ttft.labels(cls).observe(max(0.0, ttft_s))
        if latency_s is not None:
            self.request_latency.labels(cls).observe(max(0.0, latency_s))
            if prompt_tokens is not None:
                lane = prompt_lane(prompt_tokens, self.prompt_threshold_tokens)
                self.request_latency_by_prompt.labels(lane).observe(max(0.0, latency_s))

    def observe_record(self, rec: RequestRecord) -> None:
        """One request the proxy finished (its recorder callback)."""
        self.observe_request(
            rec.job_class.name if rec.job_class is not None else None,
            rec.pool_id,
            rec.e2e_s,
            ok=rec.ok,
            prompt_tokens=rec.prompt_tokens,
            ttft_s=rec.ttft_s if rec.stream else None,  # a whole response: its first byte is last
            # the pool refused it as the client's error (a 4xx passed back); a disconnect
            # (499), a timeout (408) or a throttle (429) is a failure
            client_error=(rec.error or "").startswith("upstream_status_4")
            and rec.status not in (408, 429),
        )

    def observe_decision(self, d: Decision) -> None:
        if d.solve_ms is not None:
            self.decision_seconds.labels(d.layer).observe(d.solve_ms / 1e3)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsDecisionLog(DecisionLog):
    """A :class:`DecisionLog` that also feeds ``coolserve_decision_seconds``."""

    def __init__(
        self,
        metrics: Metrics,
        path: str | os.PathLike[str] | None = None,
        keep_last: int = 10_000,
    ) -> None:
        super().__init__(path, keep_last)
        self.metrics = metrics

    def record(self, d: Decision) -> Decision:
        super().record(d)
        self.metrics.observe_decision(d)
        return d


class DaemonCollector(Collector):
    """Reads the daemon and its adapters at scrape time."""

    def __init__(self, daemon: Daemon, metrics: Metrics) -> None:
        self.daemon = daemon
        self.metrics = metrics

    def describe(self) -> list[Metric]:
        return []  # unchecked collector: families vary with what the adapters can read

    def collect(self) -> Iterator[Metric]:
        yield from self._gpus()
        yield from self._cooling()
        yield from self._daemon()
        errors = CounterMetricFamily(
            PREFIX + "telemetry_errors",
            "Adapter reads that failed during a scrape",
            labels=["source"],
        )
        for source in ("gpu", "cooling"):
            errors.add_metric([source], float(self.metrics.telemetry_errors.get(source, 0)))
        yield errors

    def _gpus(self) -> Iterator[Metric]:
        d = self.daemon
        power = GaugeMetricFamily(
            PREFIX + "gpu_power_watts", "GPU board power draw", labels=["gpu"]
        )
        temp = GaugeMetricFamily(
            PREFIX + "gpu_temperature_celsius", "GPU die temperature", labels=["gpu"]
        )
        clock = GaugeMetricFamily(
            PREFIX + "gpu_clock_hertz", "GPU graphics (SM) clock", labels=["gpu"]
        )
        util = GaugeMetricFamily(
            PREFIX + "gpu_utilization_ratio", "GPU utilisation (0-1)", labels=["gpu"]
        )
        throttled = GaugeMetricFamily(
            PREFIX + "gpu_throttled",
            "1 when the GPU runs below its requested clock (power/thermal slowdown)",
            labels=["gpu"],
        )
        energy = CounterMetricFamily(
            PREFIX + "gpu_energy_joules",
            "GPU energy since the driver (or the simulation) started",
            labels=["gpu"],
        )
        for g in d.a.gpu.gpus():
            try:
                r = g.read()
            except Exception as e:
                self._error("gpu", e)
                continue
            lbl = [str(g.index)]
            power.add_metric(lbl, r.power_w)
            temp.add_metric(lbl, r.temperature_c)
            clock.add_metric(lbl, r.graphics_clock_mhz * 1e6)
            util.add_metric(lbl, r.utilization_frac)
            throttled.add_metric(lbl, 1.0 if r.throttled else 0.0)
            if math.isfinite(r.energy_j):  # a GPU without an energy counter has no series
                energy.add_metric(lbl, r.energy_j)
        yield from (power, temp, clock, util, throttled, energy)

    def _cooling(self) -> Iterator[Metric]:
        try:
            r = self.daemon.a.cooling.read()
        except Exception as e:
            self._error("cooling", e)
            return
        for name, doc, value in (
            ("cooling_supply_celsius", "Supply-air temperature (measured)", r.supply_c),
            ("cooling_return_celsius", "Return-air temperature (measured)", r.return_c),
            (
                "cooling_airflow_cubic_meters_per_second",
                "Airflow of the cooling unit (measured)",
                r.airflow_m3s,
            ),
            (
                "cooling_supply_setpoint_celsius",
                "Supply-air setpoint the unit holds",
                r.supply_setpoint_c,
            ),
            (
                "cooling_airflow_setpoint_cubic_meters_per_second",
                "Airflow setpoint the unit holds",
                r.airflow_setpoint_m3s,
            ),
            ("cooling_power_watts", "Cooling-unit electrical power", r.power_w),
        ):
            if value is None:
                continue
            yield GaugeMetricFamily(PREFIX + name, doc, value=float(value))

    def _daemon(self) -> Iterator[Metric]:
        d = self.daemon
        st = d.status
        yield GaugeMetricFamily(
            PREFIX + "daemon_started", "1 while the daemon runs", value=1.0 if st.started else 0.0
        )
        yield GaugeMetricFamily(
            PREFIX + "safe_mode",
            "1 while thermal safe mode holds cooling at its safe setpoint",
            value=1.0 if d.safe_mode_holds() else 0.0,
        )
        yield GaugeMetricFamily(
            PREFIX + "cooling_unit_write_failing",
            "1 while the last setpoint write to the cooling unit failed (its last accepted "
            "setpoints stay in force)",
            value=0.0 if st.cooling_unit_error is None else 1.0,
        )
        yield GaugeMetricFamily(
            PREFIX + "active_servers", "Servers kept on by sizing", value=float(st.active_servers)
        )
        pools = GaugeMetricFamily(PREFIX + "pools", "Serving pools by TP degree", labels=["tp"])
        counts: dict[int, int] = {m: 0 for m in d.cfg.tp.modes}
        in_flight = GaugeMetricFamily(
            PREFIX + "pool_jobs_in_flight", "Jobs in flight per pool", labels=["pool", "tp"]
        )
        pool_clock = GaugeMetricFamily(
            PREFIX + "pool_clock_hertz", "Clock applied to a pool's GPUs", labels=["pool", "tp"]
        )
        for p in list(d.jobs.pools.values()):
            counts[p.tp] = counts.get(p.tp, 0) + 1
            in_flight.add_metric([p.pool_id, str(p.tp)], float(p.in_flight))
            pool_clock.add_metric([p.pool_id, str(p.tp)], float(p.clock_mhz) * 1e6)
        for tp, n in sorted(counts.items()):
            pools.add_metric([str(tp)], float(n))
        yield from (pools, in_flight, pool_clock)
        split = d.jobs.split
        lane = GaugeMetricFamily(
            PREFIX + "lane_pools", "Pools per prompt lane (0 with lanes off)", labels=["lane"]
        )
        lane.add_metric(["long"], float(len(split.long_pools)) if split else 0.0)
        lane.add_metric(["short"], float(len(split.short_pools)) if split else 0.0)
        yield lane
        yield GaugeMetricFamily(
            PREFIX + "lane_long_work_ratio",
            "Long-prompt lane's share of the work the lane split uses (0-1; measured, or the "
            "initial share before any job finished)",
            value=float(d.jobs.lane_long_share),
        )
        yield GaugeMetricFamily(
            PREFIX + "clock_floor_hertz",
            "Queue-boost clock floor of every pool (0: none)",
            value=float(d.jobs.clock_floor_mhz or 0) * 1e6,
        )
        ov = GaugeMetricFamily(
            PREFIX + "override_active", "1 when an operator override is set", labels=["field"]
        )
        for name in ("supply_c", "airflow_m3s", "clock_mhz", "servers"):
            ov.add_metric([name], 0.0 if getattr(d.overrides, name) is None else 1.0)
        yield ov
        dec = CounterMetricFamily(
            PREFIX + "decisions", "Logged decisions by layer", labels=["layer"]
        )
        for layer, n in sorted(dict(d.decisions.counts).items()):
            dec.add_metric([layer], float(n))
        yield dec

    def _error(self, source: str, e: Exception) -> None:
        errs = self.metrics.telemetry_errors
        errs[source] = errs.get(source, 0) + 1
        log.warning("metrics: %s read failed: %s", source, e)
