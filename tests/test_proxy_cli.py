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
