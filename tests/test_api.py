"""REST API on the daemon running on simulated adapters (FastAPI TestClient runs the lifespan)."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from daemon.api import create_api
from daemon.classify.confusion import measured_confusion
from daemon.compose import compose
from daemon.config import config_from_mapping
from daemon.core.policy import policy_by_name
from daemon.job_classes import JobClass, combine_class, generated_class
from daemon.live import DaemonJobRouter, LiveRuntime
from daemon.proxy.router import JobInfo, JobRouter

ROOT = Path(__file__).resolve().parents[1]
CFG = {"plant": {"rack": {"n_servers": 2}}}


def _forecast(now_s: float, horizon_s: float) -> tuple[float, str]:
    return 500.0 * horizon_s, "test-constant"


@pytest.fixture(scope="module")
def live():
    cfg = config_from_mapping(CFG)
    comp = compose(cfg, dry_run=True)
    rt = LiveRuntime(
        comp.cfg,
        policy_by_name("coolserve"),
        comp,
        dry_run=True,
        forecast=_forecast,
        stepper_dt_s=0.05,
    )
    with TestClient(create_api(rt)) as client:
        yield rt, client
    # after the lifespan ended: the fail-safe ran and the adapters are closed
    assert rt.stopped


def test_healthz_and_status(live):
    rt, c = live
    h = c.get("/healthz")
    assert h.status_code == 200 and h.json()["ok"] is True
    s = c.get("/status").json()
    assert s["started"] is True and s["dry_run"] is True
    assert s["adapters"] == {"gpu": "sim", "cooling": "sim", "serving": "sim-inprocess"}
    assert s["policy"]["name"] == "coolserve"
    assert s["pools"] and all(p["ready"] and p["state"] == "ready" for p in s["pools"])
    assert s["active_servers"] >= 1 and s["n_servers"] == 2
    lim = rt.cfg.limits
    sp = s["setpoints"]
    assert lim.supply_min_c <= sp["supply_c"] <= lim.supply_max_c
    assert lim.airflow_min_m3s <= sp["airflow_m3s"] <= lim.airflow_max_m3s
    assert s["forecast_source"] == "test-constant"
    assert s["forecast"] is None  # a plain forecast function gives no account of itself
    assert s["safe_mode"] is False and s["loop_failures"] == {}
    assert s["overrides"] == {
        "supply_c": None,
        "airflow_m3s": None,
        "clock_mhz": None,
        "servers": None,
    }


def test_status_says_why_the_forecast_model_was_refused():
    cfg = config_from_mapping({**CFG, "forecaster": {"lookback_steps": 8}})  # shipped: 144
    comp = compose(cfg, dry_run=True)
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, dry_run=True)
    with TestClient(create_api(rt)) as c:
        fc = c.get("/status").json()["forecast"]
    assert fc["model_loaded"] is False and fc["model"].startswith("model refused")
    assert "lookback_steps is 144 in the model, 8" in fc["model"]
    assert fc["active"] in {"unknown", "prior", "persistence", "ridge"} and fc["reason"]


def test_decisions_tail_and_filter(live):
    _, c = live
    r = c.get("/decisions", params={"layer": "clock_map", "n": 5}).json()
    assert r["n"] == 1 and r["decisions"][0]["layer"] == "clock_map"
    assert {"clock_map", "sizing", "tp_window"} <= set(r["layers"])
    all_ = c.get("/decisions", params={"n": 3}).json()
    assert all_["n"] == 3
    bad = c.get("/decisions", params={"n": 0})
    assert bad.status_code == 422 and bad.json()["detail"][0]["field"] == "n"


def test_override_out_of_range_names_field_and_range(live):
    _, c = live
    r = c.put("/overrides", json={"supply_c": 40.0, "airflow_m3s": 0.1, "servers": 3})
    assert r.status_code == 422
    errs = {e["field"]: e for e in r.json()["detail"]}
    assert set(errs) == {"supply_c", "airflow_m3s", "servers"}
    assert errs["supply_c"]["min"] == 18.0 and errs["supply_c"]["max"] == 27.0
    assert "limits.supply_min_c" in errs["supply_c"]["msg"]
    assert errs["servers"]["max"] == 2
    # nothing was applied
    assert c.get("/overrides").json()["overrides"]["supply_c"] is None


def test_override_type_unknown_and_empty_bodies_are_422(live):
    _, c = live
    r = c.put("/overrides", json={"supply_c": "cold"})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "supply_c"
    r = c.put("/overrides", json={"fan_pct": 50})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "fan_pct"
    r = c.put("/overrides", json={})
    assert r.status_code == 422
    assert c.delete("/overrides/fan_pct").status_code == 404


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('{"servers": true}', "servers"),
        ('{"servers": "3"}', "servers"),
        ('{"supply_c": "20"}', "supply_c"),
        ('{"clock_mhz": "1200"}', "clock_mhz"),
        ('{"servers": 2.0}', "servers"),
    ],
)
def test_override_values_of_the_wrong_json_type_are_refused(live, body, field):
    """Strict types: true is not 1, "20" is not 20 (lax parsing accepted both)."""
    _, c = live
    r = c.put("/overrides", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == field
    assert c.get("/overrides").json()["overrides"][field] is None


@pytest.mark.parametrize(
    "body",
    [
        '{"supply_c": NaN}',
        '{"supply_c": Infinity}',
        '{"airflow_m3s": -Infinity}',
        '{"supply_c": 1e400}',
        '{"clock_mhz": ' + "9" * 400 + "}",
    ],
)
def test_a_non_finite_override_is_a_422_naming_the_field(live, body):
    """JSON has no NaN: the error body carries the value as a string (was a 500)."""
    _, c = live
    r = c.put("/overrides", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    (e,) = r.json()["detail"]
    assert e["field"] in ("supply_c", "airflow_m3s", "clock_mhz") and isinstance(e["value"], str)


def test_errors_say_what_is_wrong_with_the_request(live):
    _, c = live
    r = c.put("/overrides", content='{"supply_c": 20', headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["msg"].startswith("body is not valid JSON")
    r = c.put("/overrides", content='{"supply_c": 20}')  # curl -d without a content type
    assert r.status_code == 422 and "Content-Type: application/json" in r.json()["detail"][0]["msg"]
    r = c.get("/nope")
    assert r.status_code == 404 and r.json()["error"] == "not found"
    assert "GET /status" in r.json()["detail"][0]["msg"]
    r = c.patch("/overrides", json={})
    assert r.status_code == 405 and r.json()["detail"][0]["msg"].startswith("PATCH is not allowed")
    assert "allow" in {k.lower() for k in r.headers}
    r = c.get("/decisions", params={"layer": "bogus"}).json()
    assert r["n"] == 0 and "layers logged: " in r["note"]


def test_override_set_clear_and_logged(live):
    rt, c = live
    r = c.put("/overrides", json={"supply_c": 22.0, "clock_mhz": 1000})
    assert r.status_code == 200
    body = r.json()
    assert body["overrides"]["supply_c"] == 22.0 and body["applied_clock_mhz"] == 997
    assert rt.daemon.overrides.clock_mhz == 1000
    # new jobs get the override clock (snapped down to a supported one)
    assert rt.daemon.jobs.decide_clock(2, JobClass.L, 0.0) == 997
    logged = c.get("/decisions", params={"layer": "override", "n": 1}).json()["decisions"][0]
    assert logged["output"]["supply_c"] == 22.0 and logged["inputs"]["request"]["clock_mhz"] == 1000
    r = c.delete("/overrides/clock_mhz").json()
    assert r["overrides"]["clock_mhz"] is None and r["overrides"]["supply_c"] == 22.0
    r = c.delete("/overrides").json()
    assert all(v is None for v in r["overrides"].values())


def test_a_cooling_decision_under_an_override_logs_the_proposal_and_why(live):
    rt, c = live
    d = rt.daemon
    assert c.put("/overrides", json={"airflow_m3s": 2.9}).status_code == 200
    try:
        d._decide_cooling()
        rec = c.get("/decisions", params={"layer": "cooling", "n": 1}).json()["decisions"][0]
        assert rec["output"]["airflow_m3s"] == 2.9  # the MPC's own choice is another value
        assert rec["output"]["proposed"]["airflow_m3s"] != 2.9
        assert "written instead: operator override airflow_m3s" in rec["reason"]
    finally:
        c.delete("/overrides")


def test_a_servers_override_resizes_at_once_and_its_clearing_too(live):
    """It waited for the next sizing period (30 min), and was ignored before a forecast."""
    rt, c = live
    d = rt.daemon

    def last_sizing() -> dict:
        return c.get("/decisions", params={"layer": "sizing", "n": 1}).json()["decisions"][0]

    before = len(d.decisions.tail("sizing", 10_000))
    assert c.put("/overrides", json={"servers": 1}).status_code == 200
    for _ in range(200):
        if len(d.decisions.tail("sizing", 10_000)) > before:
            break
        time.sleep(0.01)
    rec = last_sizing()
    assert rec["output"]["n_servers"] == 1 and "operator override: 1 servers" in rec["reason"]
    assert c.delete("/overrides/servers").status_code == 200
    for _ in range(200):
        if "operator override" not in last_sizing()["reason"]:
            break
        time.sleep(0.01)
    assert "operator override" not in last_sizing()["reason"]


def test_safe_mode_outranks_cooling_override(live):
    rt, c = live
    d = rt.daemon
    lim = rt.cfg.limits
    assert c.put("/overrides", json={"supply_c": 27.0, "airflow_m3s": 1.0}).status_code == 200
    try:
        d._enter_safe_mode(d.clock.now_s(), "test: GPU above the hard limit")
        assert rt.composition.world.supply_c == lim.supply_min_c
        assert rt.composition.world.airflow_m3s == lim.airflow_max_m3s
        s = c.get("/status").json()
        assert s["safe_mode"] is True
        assert c.get("/healthz").json()["safe_mode"] is True
        assert any("safe mode" in n for n in c.get("/overrides").json()["notes"])
        assert "coolserve_safe_mode 1.0" in c.get("/metrics").text
    finally:
        d._safe_until_s = -1.0  # let the hold expire for the other tests
        c.delete("/overrides")
    # the hold has run out: every view says so at once, before the next telemetry tick clears
    # the flag itself
    assert c.get("/status").json()["safe_mode"] is False
    assert c.get("/healthz").json()["safe_mode"] is False
    assert c.get("/overrides").json()["safe_mode"] is False
    assert "coolserve_safe_mode 0.0" in c.get("/metrics").text


def test_metrics_endpoint(live):
    _, c = live
    r = c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in (
        'coolserve_gpu_power_watts{gpu="0"}',
        'coolserve_gpu_clock_hertz{gpu="15"}',
        "coolserve_cooling_supply_celsius",
        "coolserve_active_servers",
        'coolserve_decisions_total{layer="sizing"}',
        "coolserve_safe_mode",
    ):
        assert name in text


def test_dry_run_clients_flow_through_the_job_path(live):
    rt, c = live
    st = rt.stepper
    for _ in range(400):
        st.step(0.5)  # synthetic arrivals, rack step, finishes (called directly: deterministic)
    assert st.admitted > 0 and st.finished > 0
    s = c.get("/status").json()
    assert s["jobs"]["admitted"] >= st.admitted
    assert "coolserve_requests_total{" in c.get("/metrics").text
    assert s["job_priority"] == "shortest_prompt"  # the coolserve policy sends priorities
    assert s["job_priority_aging_per_s"] == 0.0
    lanes = s["lanes"]
    assert set(lanes) >= {"enabled", "threshold_tokens", "long_pools", "short_pools"}
    if lanes["long_pools"]:  # every pool of a lane is listed with its lane
        by_id = {p["pool_id"]: p["lane"] for p in s["pools"]}
        assert all(by_id[p] == "long" for p in lanes["long_pools"])
    assert "coolserve_lane_pools{" in c.get("/metrics").text


def _finished_by_class(metrics_text: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for cls, v in re.findall(
        r'coolserve_requests_total\{class="(\w+)",pool="[^"]*"\} (\S+)', metrics_text
    ):
        out[cls] = out.get(cls, 0.0) + float(v)
    return out


def _dry_run_calling_every_job(predicted: JobClass) -> LiveRuntime:
    """A coolserve dry run whose classifier predicts ``predicted`` for every job."""
    comp = compose(config_from_mapping(CFG), dry_run=True)
    confusion = np.zeros((3, 3))
    confusion[:, int(predicted)] = 1.0
    return LiveRuntime(
        comp.cfg,
        policy_by_name("coolserve"),
        comp,
        dry_run=True,
        forecast=_forecast,
        confusion=confusion,
    )


def test_dry_run_jobs_get_the_classifiers_measured_confusion_never_the_truth():
    cfg = config_from_mapping(CFG)
    comp = compose(cfg, dry_run=True)
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, dry_run=True, forecast=_forecast)
    assert np.array_equal(rt.stepper.confusion, measured_confusion(cfg.classifier))
    oracle = LiveRuntime(comp.cfg, policy_by_name("oracle"), comp, dry_run=True, forecast=_forecast)
    assert oracle.stepper.confusion is None  # only the oracle sees the true class
    # a classifier that calls every job long: every synthetic job is then L, whatever its tokens
    rt = _dry_run_calling_every_job(JobClass.L)
    with TestClient(create_api(rt)) as c:
        for _ in range(300):
            rt.stepper.step(0.5)
        by_class = _finished_by_class(c.get("/metrics").text)
    assert rt.stepper.finished > 0 and by_class == {"L": float(rt.stepper.finished)}


def test_dry_run_raises_the_class_of_a_job_that_outgrows_it():
    """A classifier that calls every job short: a job whose generated tokens pass S's bound is
    reclassified while it runs (as the proxy does), so it finishes in the class its tokens
    imply, not the one predicted."""
    rt = _dry_run_calling_every_job(JobClass.S)
    classes = rt.daemon.cfg.classes
    above_prediction = 0
    with TestClient(create_api(rt)):
        for _ in range(300):
            rt.stepper.step(0.5)
            for _, jc, c, g in rt.stepper._jobs.values():
                assert jc <= combine_class(c, generated_class(g, classes), classes)
                above_prediction += jc > combine_class(c, JobClass.S, classes)
        watched = set(rt.stepper._watch)
        running = set(rt.stepper._jobs)
    assert rt.stepper.reclassified > 0 and above_prediction > 0
    assert watched <= running  # finished jobs leave the watch list


def test_daemon_job_router_admits_onto_the_daemon_pools(live):
    rt, _ = live
    router = DaemonJobRouter(rt.daemon)
    assert isinstance(router, JobRouter)  # the proxy's protocol
    job = JobInfo("req-1", "m", "chat", False, 50, 20, JobClass.S, (1.0, 0.0, 0.0), 0.0)
    before = rt.daemon.jobs.finished
    adm = router.admit(job)
    assert adm.pool_id in rt.daemon.jobs.pools
    assert adm.base_url.startswith("sim://") and adm.clock_mhz > 0
    jid = router._ids["req-1"]
    job = rt.daemon.jobs._jobs[jid]
    assert job.job_class == JobClass.S
    router.progress("req-1", 90)  # still within S: nothing changes
    assert job.job_class == JobClass.S
    router.progress("req-1", 400)  # outgrew S: the job is L now, its clock the one L needs
    assert job.job_class == JobClass.L
    pool = rt.daemon.jobs.pools[adm.pool_id]
    assert job.clock_mhz >= rt.daemon._decide_clock(pool.tp, JobClass.L, pool.temp_offset_k)
    router.finish("req-1", 0.0, 50, 400, ok=True)
    assert rt.daemon.jobs.finished == before + 1
    router.finish("req-1", 0.0, 50, 400, ok=True)  # a second finish is ignored
    assert rt.daemon.jobs.finished == before + 1


def test_a_stop_during_start_up_cancels_the_start_first():
    """uvicorn's forced exit (a second Ctrl-C while vLLM loads) skips the lifespan's cancel;
    the runtime's stop must not leave start() bringing up pools after the fail-safe."""
    import asyncio

    cfg = config_from_mapping(CFG)
    comp = compose(cfg, dry_run=True)
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, dry_run=True, forecast=_forecast)
    came_up: list[str] = []
    real_start = rt.daemon.start

    async def slow_start() -> None:  # pools loading weights
        await asyncio.sleep(5.0)
        came_up.append("pools")
        await real_start()

    rt.daemon.start = slow_start  # type: ignore[method-assign]

    async def main() -> None:
        task = asyncio.create_task(rt.start())
        await asyncio.sleep(0.1)
        await rt.stop()
        assert task.done()
        await asyncio.sleep(0.1)

    asyncio.run(main())
    assert came_up == [] and isinstance(rt.start_error, asyncio.CancelledError)
    assert rt.stopped and comp.closed


def test_stop_restores_clocks_and_cooling():
    cfg = config_from_mapping(CFG)
    comp = compose(cfg, dry_run=True)
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, dry_run=True, forecast=_forecast)
    gpus = comp.adapters.gpu.gpus()
    with TestClient(create_api(rt)) as c:
        assert c.get("/healthz").status_code == 200
        assert any(g.read().graphics_clock_mhz != g.default_clock_mhz() for g in gpus)
        c.put("/overrides", json={"supply_c": 26.0})
    assert all(g.read().graphics_clock_mhz == g.default_clock_mhz() for g in gpus)
    assert all(g._locked is None for g in gpus)
    assert comp.world.supply_c == cfg.limits.supply_min_c
    assert comp.world.airflow_m3s == cfg.limits.airflow_max_m3s
    assert rt.decisions.last("safety").reason == "daemon stopped"
    assert rt.stop_summary["errors"] == []
    # stopped: health says so (the app object still answers without its lifespan)
    with TestClient(create_api(rt, manage_lifecycle=False)) as c:
        assert c.get("/healthz").status_code == 503


# --- the real command: start, answer, SIGTERM, restore -----------------------------------------
def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_coolserve_run_dry_run_smoke(tmp_path):
    port = _free_port()
    cfg = tmp_path / "c.yaml"
    cfg.write_text("plant: {rack: {n_servers: 2}}\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon", "--config", str(cfg), "run", "--dry-run", "--port",
         str(port), "--load-rps", "20", "--json", "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.communicate()[1]
            try:
                if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "daemon did not come up"
            time.sleep(0.2)
        status = httpx.get(base + "/status", timeout=5).json()
        assert status["started"] and status["pools"]
        metrics = httpx.get(base + "/metrics", timeout=5).text
        clocks = [
            float(line.split()[-1])
            for line in metrics.splitlines()
            if line.startswith("coolserve_gpu_clock_hertz{")
        ]
        assert len(clocks) == 16 and any(c != 1312e6 for c in clocks)  # standby / pool clocks
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["stopped"] and summary["errors"] == []
    assert summary["gpu_clocks_after_reset_mhz"] == {"1312": 16}  # every clock back at default
    assert "SIGTERM: stopping" in err


def test_live_proxy_routes_through_the_daemon(tmp_path):
    """Not a dry run: HTTP sim pools, the proxy on proxy.port, requests counted per class/pool."""
    cfg = config_from_mapping({**CFG, "proxy": {"port": _free_port()}})
    comp = compose(cfg)
    assert comp.names["serving"] == "sim"
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, forecast=_forecast)
    with TestClient(create_api(rt)) as c:
        assert rt.proxy_url == f"http://127.0.0.1:{cfg.proxy.port}"
        assert type(rt.classifier).__name__ == "AsyncClassifierAdapter"  # cfg.classifier
        pool = c.get("/status").json()["pools"][0]
        assert pool["base_url"].startswith("http://127.0.0.1:")

        def chat(stream: bool) -> httpx.Response:
            body = {
                "model": cfg.serving.served_model_name,
                "messages": [{"role": "user", "content": "hello"}],
                "max_tokens": 4,
                "stream": stream,
            }
            return httpx.post(rt.proxy_url + "/v1/chat/completions", json=body, timeout=30)

        r = chat(stream=False)
        assert r.status_code == 200, r.text
        assert c.get("/status").json()["jobs"] == {"admitted": 1, "finished": 1}
        text = c.get("/metrics").text
        assert f'coolserve_requests_total{{class="S",pool="{pool["pool_id"]}"}} 1.0' in text
        assert 'coolserve_request_latency_seconds_count{class="S"} 1.0' in text
        # a whole response has no TTFT of its own (its first byte is its last); a stream has
        assert 'coolserve_request_ttft_seconds_count{class="S"}' not in text
        r = chat(stream=True)
        assert r.status_code == 200, r.text
        text = c.get("/metrics").text
        assert 'coolserve_request_ttft_seconds_count{class="S"} 1.0' in text
    assert rt.stop_summary["errors"] == []


def test_no_pool_ready_is_a_startup_error_and_restores(monkeypatch):
    """A crashed backend (every pool start fails): start-up fails with the backend's reason."""
    from adapters.serving.base import ServingError
    from daemon.compose import StartupError

    comp = compose(config_from_mapping(CFG))
    serving = comp.adapters.serving

    async def crash(pool_id: str, timeout_s: float):
        raise ServingError(f"pool {pool_id} failed: vLLM exited with code 1; log runs/x.log")

    monkeypatch.setattr(serving, "wait_ready", crash)
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, forecast=_forecast)
    want = r"^serving.backend sim: no serving pool became ready: pool \S+ failed: vLLM exited"
    with pytest.raises(StartupError, match=want), TestClient(create_api(rt)):
        pass
    assert rt.stopped and rt.start_error is not None
    gpus = comp.adapters.gpu.gpus()
    assert all(g.read().graphics_clock_mhz == g.default_clock_mhz() for g in gpus)
    assert comp.closed


def test_busy_proxy_port_is_a_startup_error():
    from daemon.compose import StartupError

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        cfg = config_from_mapping({**CFG, "proxy": {"port": s.getsockname()[1]}})
        comp = compose(cfg)
        rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, forecast=_forecast)
        want = r"^proxy: cannot listen on 127.0.0.1:\d+"
        with pytest.raises(StartupError, match=want), TestClient(create_api(rt)):
            pass
    finally:
        s.close()
    assert rt.stopped and comp.closed
    assert all(g.read().graphics_clock_mhz == 1312 for g in comp.adapters.gpu.gpus())


def test_run_exits_2_when_the_backend_crashes_at_start(monkeypatch, tmp_path, capsys):
    """``coolserve run`` (API first, daemon starting in the background): a backend whose every
    pool crashes while starting shuts the server down and exits 2 with the backend's reason."""
    import daemon.compose as compose_mod
    from adapters.serving.base import ServingError
    from adapters.serving.sim_server import SimServerBackend
    from daemon.cli import main

    class CrashingBackend(SimServerBackend):
        async def wait_ready(self, pool_id: str, timeout_s: float):
            raise ServingError(f"pool {pool_id} failed: vLLM exited with code 1 (CUDA OOM)")

    real = compose_mod._load
    monkeypatch.setattr(
        compose_mod,
        "_load",
        lambda spec: CrashingBackend if spec == compose_mod.SERVING_BACKENDS["sim"] else real(spec),
    )
    monkeypatch.setattr("daemon.live.LiveRuntime._default_forecast", lambda self: _forecast)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"plant: {{rack: {{n_servers: 2}}}}\nproxy: {{port: {_free_port()}}}\n")
    rc = main(["--config", str(cfg), "run", "--port", str(_free_port()), "--log-level", "error"])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [x for x in err.splitlines() if x.startswith("coolserve: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.fullmatch(
        r"coolserve: error: serving.backend sim: no serving pool became ready: pool \S+ "
        r"failed: vLLM exited with code 1 \(CUDA OOM\)",
        lines[0],
    )


def test_a_failed_restore_is_reported_and_the_rest_still_restored():
    from adapters.cooling.base import CoolingUnitUnreachable

    comp = compose(config_from_mapping(CFG), dry_run=True)
    rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, dry_run=True, forecast=_forecast)
    gpus = comp.adapters.gpu.gpus()

    def unreachable(supply_c: float, airflow_m3s: float) -> None:
        raise CoolingUnitUnreachable("cooling unit 10.0.0.20:502 (unit id 1): no response")

    with TestClient(create_api(rt)):
        comp.adapters.cooling.write_setpoints = unreachable  # the unit goes away while running
    errors = rt.stop_summary["errors"]
    assert errors == ["cooling unit: cooling unit 10.0.0.20:502 (unit id 1): no response"]
    assert all(g.read().graphics_clock_mhz == g.default_clock_mhz() for g in gpus)
    assert comp.closed


def test_a_cooling_unit_lost_while_running_is_logged_once_and_shown_in_status(live, caplog):
    import logging

    from adapters.cooling.base import CoolingUnitUnreachable

    rt, c = live
    d, unit = rt.daemon, rt.composition.adapters.cooling
    write = unit.write_setpoints
    why = "cooling unit 10.0.0.20:502 (unit id 1): no response"

    def unreachable(supply_c: float, airflow_m3s: float) -> None:
        raise CoolingUnitUnreachable(why)

    assert c.get("/status").json()["cooling_unit_error"] is None
    before = c.get("/status").json()["setpoints"]
    with caplog.at_level(logging.WARNING, logger="coolserve.daemon"):
        unit.write_setpoints = unreachable
        try:
            for _ in range(3):  # three cooling decisions while the unit is away
                d._apply_cooling(22.0, 2.0, "test")
            s = c.get("/status").json()
            assert s["cooling_unit_error"] == why
            assert s["setpoints"] == before  # what the unit last accepted, not what was asked
            assert "coolserve_cooling_unit_write_failing 1.0" in c.get("/metrics").text
        finally:
            unit.write_setpoints = write
        d._apply_cooling(22.0, 2.0, "test")
    s = c.get("/status").json()
    assert s["cooling_unit_error"] is None and s["setpoints"] == {
        "supply_c": 22.0,
        "airflow_m3s": 2.0,
    }
    assert "coolserve_cooling_unit_write_failing 0.0" in c.get("/metrics").text
    msgs = [r.getMessage() for r in caplog.records if r.name == "coolserve.daemon"]
    assert sum(why in m for m in msgs) == 1, msgs  # once per outage, not per decision
    assert sum("answers again" in m for m in msgs) == 1, msgs


def test_safe_mode_outranks_a_clock_override(live):
    rt, c = live
    d = rt.daemon
    top = max(d.a.gpu.gpus()[0].supported_graphics_clocks_mhz())
    assert c.put("/overrides", json={"clock_mhz": top}).status_code == 200
    low = d.clock_map.applied_mhz[0]
    try:
        d._enter_safe_mode(d.clock.now_s(), "test: GPU above the hard limit")
        assert d.jobs.pools and all(p.clock_mhz == low for p in d.jobs.pools.values())
        gpus = d.a.gpu.gpus()
        for p in d.jobs.pools.values():  # written to the GPUs, not only planned
            assert all(gpus[g].read().graphics_clock_mhz == low for g in p.gpu_indices)
        assert d._decide_clock(8, JobClass.L, 0.0) == low  # new jobs too, override or not
    finally:
        d._safe_until_s = -1.0
        d.status.safe_mode = False
        c.delete("/overrides")
    assert d._decide_clock(8, JobClass.L, 0.0) == d.dvfs.clock_for(8, JobClass.L, 0.0)


async def _stream(session, url: str, model: str, max_tokens: int) -> tuple[int, bool]:
    """(status, whether the stream ended with [DONE] and no error event)."""
    body = {"model": model, "prompt": "hi", "max_tokens": max_tokens, "stream": True}
    try:
        async with session.post(url + "/v1/completions", json=body) as r:
            text = (await r.read()).decode()
            return r.status, text.rstrip().endswith("data: [DONE]") and '"error"' not in text
    except Exception:  # cut at the TCP level
        return -1, False


def test_a_stop_lets_the_requests_in_flight_finish_and_a_hurry_cuts_them(caplog, capfd):
    """SIGTERM under load failed every request in flight: the proxy was stopped forced and its
    upstream session closed under the handlers (audit: 100 of 100 failed)."""
    import asyncio

    import aiohttp

    async def run(hurry: bool) -> tuple[list, float]:
        cfg = config_from_mapping({**CFG, "proxy": {"port": _free_port(), "drain_timeout_s": 30}})
        comp = compose(cfg)
        rt = LiveRuntime(comp.cfg, policy_by_name("coolserve"), comp, forecast=_forecast)
        await rt.start()
        model = cfg.serving.served_model_name
        async with aiohttp.ClientSession() as s:
            tasks = [asyncio.create_task(_stream(s, rt.proxy_url, model, 40)) for _ in range(12)]
            await asyncio.sleep(0.3)  # the streams are under way
            t0 = time.monotonic()
            stop = asyncio.create_task(rt.stop())
            if hurry:
                await asyncio.sleep(0.05)
                rt.hurry()
            results = await asyncio.gather(*tasks)
            await stop
            return results, time.monotonic() - t0

    results, _ = asyncio.run(run(hurry=False))
    assert results == [(200, True)] * 12
    results, took_s = asyncio.run(run(hurry=True))
    assert not all(ok for _, ok in results) and took_s < 5.0
    # the cut is what was asked for: no "Exception in ASGI application" traceback (audit)
    logged = [r.getMessage() for r in caplog.records] + [capfd.readouterr().err]
    assert not [m for m in logged if "Exception in ASGI application" in m]
