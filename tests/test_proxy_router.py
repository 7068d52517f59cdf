"""DispatchRouter: capacity shares, exclusion, draining, clock requests; request parsing."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.classify.features import RequestFeatures
from daemon.job_classes import JobClass
from daemon.proxy.classifier import ClassifyRequest, LengthClassifier
from daemon.proxy.errors import ProxyError
from daemon.proxy.parse import CHAT, COMPLETIONS, parse_request, upstream_body
from daemon.proxy.router import (
    DispatchRouter,
    JobInfo,
    JobRouter,
    NoPoolAvailable,
    PoolRoute,
    retry_job,
)


def job(i: int, cls: JobClass = JobClass.S, prompt: int = 10) -> JobInfo:
    return JobInfo(f"j{i}", "m", "completions", True, prompt, 16, cls, (1.0, 0.0, 0.0), 0.0)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Clocks:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def job_needs(self, pool_id: str, job_id: str, clock_mhz: float) -> None:
        self.calls.append(("needs", pool_id, job_id, clock_mhz))

    def job_done(self, pool_id: str, job_id: str) -> None:
        self.calls.append(("done", pool_id, job_id))


def test_router_satisfies_protocol():
    assert isinstance(DispatchRouter(), JobRouter)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.5, 20.0), min_size=1, max_size=5), st.integers(1, 200))
def test_shares_never_drift_more_than_one_job(caps, n):
    r = DispatchRouter()
    for i, c in enumerate(caps):
        r.add_pool(PoolRoute(f"p{i}", f"http://h{i}", 1, c))
    counts = dict.fromkeys(range(len(caps)), 0)
    total = sum(caps)
    for k in range(n):
        a = r.admit(job(k))
        counts[int(a.pool_id[1:])] += 1
        for i, c in enumerate(caps):
            assert abs(counts[i] - (k + 1) * c / total) < 1.0 + 1e-9


def test_dispatch_is_deterministic():
    def run():
        r = DispatchRouter()
        for i, c in enumerate([1.0, 2.0, 4.0]):
            r.add_pool(PoolRoute(f"p{i}", "u", 1, c))
        return [r.admit(job(k)).pool_id for k in range(30)]

    assert run() == run()


def test_no_pool_raises():
    r = DispatchRouter()
    with pytest.raises(NoPoolAvailable):
        r.admit(job(0))
    r.add_pool(PoolRoute("a", "u", 1, 1.0))
    r.set_accepting("a", False)
    with pytest.raises(NoPoolAvailable):
        r.admit(job(0))


def test_exclusion_expires_and_retry_avoids_failed_pool():
    clock = Clock()
    r = DispatchRouter(exclude_for_s=5.0, now_s=clock)
    r.add_pool(PoolRoute("a", "ua", 1, 1.0))
    r.add_pool(PoolRoute("b", "ub", 1, 1.0))
    first = r.admit(job(0))
    r.finish("j0", 0.0, 0, 0, False)
    again = r.admit(retry_job(job(0), first.pool_id))
    assert again.pool_id != first.pool_id
    r.finish("j0", 0.0, 0, 0, True)
    r.exclude("a")
    assert {r.admit(job(k)).pool_id for k in range(1, 6)} == {"b"}
    clock.t = 5.1
    assert "a" in {r.admit(job(k)).pool_id for k in range(6, 10)}
    with pytest.raises(NoPoolAvailable):
        r.admit(retry_job(retry_job(job(99), "a"), "b"))


def test_draining_pool_keeps_in_flight_until_finished():
    r = DispatchRouter()
    r.add_pool(PoolRoute("old", "u1", 1, 1.0))
    a = r.admit(job(0))
    assert a.pool_id == "old" and r.in_flight("old") == 1
    r.set_pools([PoolRoute("new", "u2", 2, 2.0)])
    assert r.accepting() == ["new"]
    assert r.admit(job(1)).pool_id == "new"
    assert r.in_flight("old") == 1
    r.finish("j0", 1.0, 10, 5, True)
    assert r.in_flight("old") == 0
    r.remove_pool("old")
    assert [p.pool_id for p in r.routes()] == ["new"]


def test_clock_requests_follow_job_and_rise_when_it_outgrows_its_class():
    clocks = Clocks()
    mhz = {JobClass.S: 900.0, JobClass.M: 1200.0, JobClass.L: 1500.0}
    r = DispatchRouter(clock_requester=clocks, clock_for=lambda tp, c: mhz[c] + tp)
    r.add_pool(PoolRoute("a", "u", 2, 1.0))
    adm = r.admit(job(0, JobClass.S))
    assert adm.clock_mhz == 902.0 and adm.job_class == JobClass.S
    r.progress("j0", 50)  # still S
    r.progress("j0", 120)  # now M
    r.progress("j0", 400)  # now L
    r.finish("j0", 2.0, 10, 400, True)
    assert clocks.calls == [
        ("needs", "a", "j0", 902.0),
        ("needs", "a", "j0", 1202.0),
        ("needs", "a", "j0", 1502.0),
        ("done", "a", "j0"),
    ]


def test_long_context_forces_class_up():
    r = DispatchRouter()
    r.add_pool(PoolRoute("a", "u", 1, 1.0))
    assert r.admit(job(0, JobClass.S, prompt=2000)).job_class == JobClass.L


def test_parse_and_upstream_body():
    raw = json.dumps(
        {"model": "m", "prompt": "abcd" * 10, "stream": True, "max_tokens": 7}
    ).encode()
    p = parse_request(raw, COMPLETIONS)
    assert (p.model, p.stream, p.max_tokens, p.prompt_tokens_est) == ("m", True, 7, 10)
    up = json.loads(upstream_body(p))
    assert up["stream_options"] == {"include_usage": True} and up["max_tokens"] == 7
    raw2 = json.dumps({"model": "m", "prompt": [1, 2, 3]}).encode()
    assert upstream_body(parse_request(raw2, COMPLETIONS)) == raw2  # untouched
    chat = {
        "model": "m",
        "messages": [{"role": "user", "content": [{"type": "text", "text": "hi"}]}],
    }
    pc = parse_request(json.dumps({**chat, "max_completion_tokens": 3}).encode(), CHAT)
    assert pc.prompt_text == "hi" and pc.max_tokens == 3
    # the proxy and the classifier read one bound, as vLLM does: max_completion_tokens when set
    both = {**chat, "max_tokens": 500, "max_completion_tokens": 50}
    nulled = {**chat, "max_tokens": 50, "max_completion_tokens": None}
    for body, bound in ((both, 50), (nulled, 50)):
        p2 = parse_request(json.dumps(body).encode(), CHAT)
        f = RequestFeatures.from_openai_body(CHAT, body)
        assert p2.max_tokens == f.max_tokens == bound
    done = {"model": "m", "prompt": "x", "max_tokens": 9, "max_completion_tokens": 2}
    assert (
        parse_request(json.dumps(done).encode(), COMPLETIONS).max_tokens == 9
    )  # not on /v1/completions
    assert RequestFeatures.from_openai_body(COMPLETIONS, done).max_tokens == 9
    with pytest.raises(ProxyError) as e:
        parse_request(b'{"model": "m", "prompt": "x", "stream_options": 3}', COMPLETIONS)
    assert e.value.status == 400 and e.value.param == "stream_options"


@given(st.binary(max_size=300))
def test_parse_never_raises_anything_but_proxy_error(raw):
    for ep in (COMPLETIONS, CHAT):
        try:
            parse_request(raw, ep)
        except ProxyError as e:
            assert e.status == 400


def test_length_classifier():
    c = LengthClassifier(expected_gen_tokens=128)
    req = ClassifyRequest("completions", "m", "x", 10, None)
    assert c.predict(req).job_class == JobClass.M
    assert c.predict(ClassifyRequest("completions", "m", "x", 10, 20)).job_class == JobClass.S
    assert c.predict(ClassifyRequest("completions", "m", "x", 1500, 20)).job_class == JobClass.L
    assert sum(c.predict(req).probs) == 1.0
