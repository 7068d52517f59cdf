"""`coolserve proxy` / `coolserve sim-pool` argument handling and the classifier hook."""

from __future__ import annotations

import asyncio

import pytest

from daemon.cli import CommandError, main
from daemon.commands.serve import parse_start, parse_upstream
from daemon.job_classes import JobClass
from daemon.proxy.classifier import ClassifyRequest


def test_parse_upstream():
    assert parse_upstream("a=http://h:1/") == ("a", "http://h:1", 1, None)
    assert parse_upstream("b=http://h:1@4") == ("b", "http://h:1", 4, None)
    assert parse_upstream("c=http://h:1@2#1500") == ("c", "http://h:1", 2, 1500.0)
    for bad in (
        "nourl",
        "a=ftp://x",
        "=http://h",
        "a=http://h#x",
        "a=http://h@2#-1",
        "a=http://h@0",
    ):
        with pytest.raises(CommandError):
            parse_upstream(bad)


def test_parse_start():
    assert parse_start("2:0,1", 3) == ("pool3-tp2", 2, (0, 1))
    for bad in ("2:0", "x:1", "1", "0:"):
        with pytest.raises(CommandError):
            parse_start(bad, 0)


def test_proxy_needs_pools(capsys):
    assert main(["proxy"]) == 2
    assert "--upstream" in capsys.readouterr().err


async def test_async_classifier_adapter_combines_context_and_observes():
    pytest.importorskip("daemon.classify.features")
    from daemon.classify.interface import ClassProbs
    from daemon.proxy.classifier import AsyncClassifierAdapter

    class Inner:
        def __init__(self) -> None:
            self.seen: list = []
            self.observed: list = []

        async def classify(self, feats):
            self.seen.append(feats)
            await asyncio.sleep(0)
            return ClassProbs(0.7, 0.2, 0.1, "fake")

        def observe(self, client_id, generated_tokens):
            self.observed.append((client_id, generated_tokens))

    inner = Inner()
    a = AsyncClassifierAdapter(inner)
    body = {"model": "m", "messages": [{"role": "user", "content": "hi"}], "max_tokens": 50}
    p = await a.classify(ClassifyRequest("chat", "m", "hi", 12, 50, "u1", body))
    assert p.job_class == JobClass.S and p.probs == (0.7, 0.2, 0.1)
    assert inner.seen[0].text == "hi" and inner.seen[0].client_id == "u1"
    assert inner.seen[0].endpoint == "/v1/chat/completions"
    p = await a.classify(ClassifyRequest("completions", "m", "x", 600, None))
    assert p.job_class == JobClass.M  # 600 context tokens: at least M
    a.observe("u1", 42)
    assert inner.observed == [("u1", 42)]


def test_proxy_start_runs_sim_pools_end_to_end(tmp_path):
    import json
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    env = dict(os.environ, COOLSERVE__SERVING__SERVED_MODEL_NAME="simmodel")
    p = subprocess.Popen(
        [sys.executable, "-m", "daemon", "proxy", "--port", str(port), "--start", "1:0",
         "--start", "2:1,2", "--classifier", "length"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = ""
        t_end = time.monotonic() + 60
        while "pools ready" not in line and time.monotonic() < t_end:
            line = p.stdout.readline()
            if not line and p.poll() is not None:
                raise AssertionError(p.stderr.read())
        assert "pool0-tp1" in line and "pool1-tp2" in line
        body = json.dumps({"model": "simmodel", "prompt": "hi", "max_tokens": 2}).encode()
        req = urllib.request.Request(
            f"http://127.0.0.1:{port}/v1/completions",
            data=body,
            headers={"Content-Type": "application/json"},
        )
        with urllib.request.urlopen(req, timeout=30) as r:
            assert json.loads(r.read())["usage"]["completion_tokens"] == 2
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0
