"""Prometheus metrics: names, base units, values read from the adapters, and the docs table."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from daemon.compose import compose
from daemon.config import config_from_mapping
from daemon.core.decision_log import Decision
from daemon.metrics import Metrics
from tests.runtimes import dry_runtime

ROOT = Path(__file__).resolve().parents[1]
BASE_UNIT = re.compile(
    r"_(watts|celsius|hertz|joules|cubic_meters_per_second|seconds|ratio|total)$"
)


@pytest.fixture(scope="module")
def rt():
    comp = compose(config_from_mapping({"plant": {"rack": {"n_servers": 2}}}), dry_run=True)
    runtime = dry_runtime(comp, tokens_per_s=1000.0)
    yield runtime
    asyncio.run(comp.aclose())


def _samples(metrics: Metrics) -> dict[str, list]:
    out: dict[str, list] = {}
    for fam in text_string_to_metric_families(metrics.render().decode()):
        for s in fam.samples:
            out.setdefault(s.name, []).append(s)
    return out


def _value(samples: dict, name: str, **labels) -> float:
    for s in samples[name]:
        if all(s.labels.get(k) == v for k, v in labels.items()):
            return s.value
    raise KeyError((name, labels))


def test_gpu_and_cooling_series_read_the_adapters(rt):
    world = rt.composition.world
    world.step(1.0)
    gpu3 = rt.composition.adapters.gpu.gpus()[3]
    gpu3.set_locked_clocks_mhz(997, 997)
    world.step(1.0)
    s = _samples(rt.metrics)
    assert len(s["coolserve_gpu_power_watts"]) == 16
    assert _value(s, "coolserve_gpu_clock_hertz", gpu="3") == 997e6
    assert _value(s, "coolserve_gpu_power_watts", gpu="3") == pytest.approx(world.gpu_power_w[3])
    assert _value(s, "coolserve_gpu_temperature_celsius", gpu="3") == pytest.approx(
        world.gpu_temps_c()[3]
    )
    assert _value(s, "coolserve_gpu_energy_joules_total", gpu="3") == pytest.approx(
        world.gpu_energy_j[3]
    )
    assert _value(s, "coolserve_cooling_supply_celsius") == world.supply_c
    assert _value(s, "coolserve_cooling_return_celsius") == pytest.approx(world.zones.return_c)
    assert _value(s, "coolserve_cooling_airflow_cubic_meters_per_second") == world.airflow_m3s
    assert _value(s, "coolserve_cooling_power_watts") == pytest.approx(world.cooling_power_w)
    assert _value(s, "coolserve_safe_mode") == 0.0
    assert _value(s, "coolserve_daemon_started") == 0.0  # constructed, not started
    assert {x.labels["tp"] for x in s["coolserve_pools"]} == {"2", "4", "8"}
    gpu3.reset_locked_clocks()


def test_every_series_has_prefix_and_base_unit(rt):
    rt.metrics.observe_request("M", "p0", 1.5)
    for fam in text_string_to_metric_families(rt.metrics.render().decode()):
        assert fam.name.startswith("coolserve_"), fam.name
        if fam.type in ("counter", "histogram"):
            continue  # *_total, *_seconds
        unitless = {
            "coolserve_active_servers",
            "coolserve_pools",
            "coolserve_lane_pools",
            "coolserve_pool_jobs_in_flight",
            "coolserve_safe_mode",
            "coolserve_cooling_unit_write_failing",
            "coolserve_daemon_started",
            "coolserve_gpu_throttled",
            "coolserve_override_active",
        }
        assert fam.name in unitless or BASE_UNIT.search(fam.name), fam.name
    assert not any(n.endswith("_created") for n in _samples(rt.metrics))


def test_requests_and_latency_histogram():
    m = Metrics()
    m.observe_request("S", "tp2-a", 0.3)
    m.observe_request("S", "tp2-a", 3.0)
    m.observe_request("L", "tp8-b", 30.0)
    m.observe_request("S", "tp2-a", None, ok=False)
    m.observe_request("M", "tp8-b", 4.0, prompt_tokens=1024)
    m.observe_request("M", "tp8-b", 2.0, prompt_tokens=1023)
    s = _samples(m)
    by_prompt = "coolserve_request_latency_by_prompt_seconds_sum"
    assert _value(s, by_prompt, prompt="long") == 4.0
    assert _value(s, by_prompt, prompt="short") == 2.0
    assert _value(s, "coolserve_requests_total", **{"class": "S", "pool": "tp2-a"}) == 2.0
    assert _value(s, "coolserve_request_failures_total", pool="tp2-a") == 1.0
    assert _value(s, "coolserve_request_latency_seconds_count", **{"class": "S"}) == 2.0
    assert _value(s, "coolserve_request_latency_seconds_sum", **{"class": "S"}) == 3.3
    assert _value(s, "coolserve_request_latency_seconds_bucket", **{"class": "S", "le": "0.5"}) == 1


def test_decisions_feed_count_and_solver_time(rt):
    log = rt.decisions
    n0 = log.counts.get("cooling", 0)
    log.record(Decision(t_s=1.0, layer="cooling", output={}, solve_ms=25.0))
    log.record(Decision(t_s=2.0, layer="cooling", output={}))  # no solve time: counted only
    s = _samples(rt.metrics)
    assert _value(s, "coolserve_decisions_total", layer="cooling") == n0 + 2
    assert _value(s, "coolserve_decision_seconds_count", layer="cooling") >= 1
    assert _value(s, "coolserve_decision_seconds_bucket", layer="cooling", le="0.05") >= 1


def test_failed_gpu_read_drops_series_and_counts_error(rt, monkeypatch):
    from adapters.gpu.base import GpuLostError

    g = rt.composition.adapters.gpu.gpus()[7]

    def lost():
        raise GpuLostError("GPU 7 fell off the bus")

    monkeypatch.setattr(g, "read", lost)
    s = _samples(rt.metrics)
    assert len(s["coolserve_gpu_power_watts"]) == 15
    assert "7" not in {x.labels["gpu"] for x in s["coolserve_gpu_power_watts"]}
    assert _value(s, "coolserve_telemetry_errors_total", source="gpu") >= 1


def test_docs_list_every_metric_family(rt):
    doc = ROOT / "docs" / "operations.md"
    if not doc.exists():
        pytest.skip("docs/operations.md not written")
    text = doc.read_text()
    rt.metrics.observe_request("S", "p", 1.0)
    names = {f.name for f in text_string_to_metric_families(rt.metrics.render().decode())}
    for fam in text_string_to_metric_families(rt.metrics.render().decode()):
        if fam.type == "counter":
            names.discard(fam.name)
            names.add(fam.name + "_total")
    missing = sorted(n for n in names if f"`{n}" not in text)
    assert not missing, f"docs/operations.md does not list {missing}"


def test_grafana_dashboard_queries_only_exposed_series(rt):
    import json

    dash = json.loads((ROOT / "deploy" / "grafana" / "coolserve.json").read_text())
    rt.metrics.observe_request("S", "p", 1.0, prompt_tokens=2000)
    rt.decisions.record(Decision(t_s=0.0, layer="tp_window", output={}, solve_ms=3.0))
    exposed: set[str] = set()
    for fam in text_string_to_metric_families(rt.metrics.render().decode()):
        suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum")}
        exposed |= {fam.name + s for s in suffixes.get(fam.type, ("",))}
    exprs = " ".join(t["expr"] for p in dash["panels"] for t in p.get("targets", []))
    used = set(re.findall(r"\bcoolserve_[a-z_]+", exprs))
    assert used and used <= exposed, sorted(used - exposed)
    brief = {
        "coolserve_gpu_power_watts",
        "coolserve_gpu_temperature_celsius",
        "coolserve_gpu_clock_hertz",
        "coolserve_gpu_energy_joules_total",
        "coolserve_cooling_supply_celsius",
        "coolserve_cooling_return_celsius",
        "coolserve_cooling_airflow_cubic_meters_per_second",
        "coolserve_cooling_power_watts",
        "coolserve_active_servers",
        "coolserve_pools",
        "coolserve_decisions_total",
        "coolserve_decision_seconds_bucket",
        "coolserve_requests_total",
        "coolserve_request_latency_seconds_bucket",
        "coolserve_safe_mode",
    }
    assert brief <= used, sorted(brief - used)
    # panels do not overlap on the 24-column grid
    cells: set[tuple[int, int]] = set()
    for p in dash["panels"]:
        g = p["gridPos"]
        mine = {
            (x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])
        }
        assert g["x"] + g["w"] <= 24 and not mine & cells, p["title"]
        cells |= mine


def test_dashboard_sums_survive_a_cooling_unit_without_a_power_point():
    """coolserve_cooling_power_watts is absent then (docs/operations.md); in PromQL a sum plus
    an empty vector is empty, so a total must fall back to 0 for that term."""
    import json

    dash = json.loads((ROOT / "deploy" / "grafana" / "coolserve.json").read_text())
    for p in dash["panels"]:
        for t in p.get("targets", []):
            e = t["expr"]
            if "coolserve_cooling_power_watts" in e and re.search(r"\)\s*[+\-*/]|[+\-*/]\s*\(", e):
                assert "or vector(0)" in e, (p.get("title"), e)


def _record(**kw):
    from daemon.job_classes import JobClass
    from daemon.proxy.records import RequestRecord

    base = dict(
        job_id="j", endpoint="completions", model="m", stream=True, status=200, ok=True,
        job_class=JobClass.S, predicted_class=JobClass.S, pool_id="p", prompt_tokens=10,
        generated_tokens=5, usage_reported=True, ttft_s=0.02, e2e_s=3.0, arrival_s=0.0,
        retried=False, clock_mhz=None,
    )  # fmt: skip
    return RequestRecord(**{**base, **kw})


def test_ttft_is_of_streamed_requests_and_pool_4xx_is_rejected_not_failed():
    m = Metrics()
    m.observe_record(_record())
    m.observe_record(_record(stream=False, ttft_s=3.0))  # a whole response: no TTFT
    pool_4xx = {"ok": False, "ttft_s": None, "error": "upstream_status_400", "status": 400}
    m.observe_record(_record(**pool_4xx))  # the client's error, as the pool says
    m.observe_record(_record(ok=False, status=429, ttft_s=None, error="upstream_status_429"))
    m.observe_record(_record(ok=False, status=502, ttft_s=None, error="upstream_status_502"))
    m.observe_record(_record(ok=False, status=499, ttft_s=None, error="client_disconnected"))
    s = _samples(m)
    assert _value(s, "coolserve_request_ttft_seconds_count", **{"class": "S"}) == 1
    assert _value(s, "coolserve_request_ttft_seconds_bucket", **{"class": "S", "le": "0.025"}) == 1
    assert _value(s, "coolserve_request_latency_seconds_count", **{"class": "S"}) == 2
    assert _value(s, "coolserve_request_rejected_total", pool="p") == 1
    assert _value(s, "coolserve_request_failures_total", pool="p") == 3  # 429, 502, disconnect


def test_a_gpu_without_an_energy_counter_has_no_energy_series(rt, monkeypatch):
    import dataclasses
    import math

    g0 = rt.daemon.a.gpu.gpus()[0]
    real = type(g0).read
    monkeypatch.setattr(
        type(g0),
        "read",
        lambda self: (
            dataclasses.replace(real(self), energy_j=math.nan) if self.index == 0 else real(self)
        ),
    )
    s = _samples(rt.metrics)
    gpus = {x.labels["gpu"] for x in s["coolserve_gpu_energy_joules_total"]}
    assert "0" not in gpus and "1" in gpus
    assert all(math.isfinite(x.value) for x in s["coolserve_gpu_energy_joules_total"])


def test_alert_rules_read_only_exposed_series(rt):
    import yaml

    rules = yaml.safe_load((ROOT / "deploy" / "prometheus" / "coolserve-rules.yml").read_text())
    rt.metrics.observe_request("S", "p", 1.0)
    exposed: set[str] = set()
    for fam in text_string_to_metric_families(rt.metrics.render().decode()):
        suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum")}
        exposed |= {fam.name + s for s in suffixes.get(fam.type, ("",))}
    exposed.add("coolserve_request_failures_total")  # present once a request failed
    alerts = [r for g in rules["groups"] for r in g["rules"]]
    assert {"CoolserveDown", "CoolserveSafeMode", "CoolserveCoolingUnitWriteFailing"} <= {
        a["alert"] for a in alerts
    }
    for a in alerts:
        used = set(re.findall(r"\bcoolserve_[a-z_]+", a["expr"]))
        assert used <= exposed, (a["alert"], sorted(used - exposed))
        assert a["labels"]["severity"] in ("critical", "warning") and a["annotations"]["summary"]


def test_sim_gpu_utilization_reads_what_its_power_is_modelled_on():
    """HTTP sim pools report busy time outside the bank; the reading showed 0 (audit)."""
    from adapters.gpu.sim import SimGpuBackend
    from daemon.compose import build_world

    world = build_world(config_from_mapping({"plant": {"rack": {"n_servers": 1}}}))
    gpus = SimGpuBackend(world).gpus()
    world.set_gpu_utilization((0, 1), 1.0)
    world.step(1.0)
    assert gpus[0].read().utilization_frac == 1.0 == gpus[1].read().utilization_frac
    assert gpus[2].read().utilization_frac == 0.0
    assert gpus[0].read().power_w > gpus[2].read().power_w
