"""Requests that generate several sequences (n > 1, a batch of prompts): the class, progress
and client history are of one sequence's length; the demand is of all of them."""

from __future__ import annotations

import json

import pytest

from daemon.job_classes import JobClass
from daemon.proxy import PoolRoute
from daemon.proxy.classifier import ClassPrediction
from daemon.proxy.parse import CHAT, COMPLETIONS, parse_request
from daemon.proxy.server import ServerHandle
from tests.test_proxy import MODEL, _post, stack  # noqa: F401 (the fixture)


@pytest.mark.parametrize(
    "body,endpoint,sequences",
    [
        ({"prompt": "x"}, COMPLETIONS, 1),
        ({"prompt": "x", "n": 3}, COMPLETIONS, 3),
        ({"prompt": ["a", "b"], "n": 2}, COMPLETIONS, 4),
        ({"prompt": [1, 2, 3]}, COMPLETIONS, 1),  # one prompt of token ids
        ({"prompt": [[1, 2], [3]]}, COMPLETIONS, 2),
        ({"prompt": "x", "n": "2"}, COMPLETIONS, 1),  # vLLM refuses it; not the proxy's field
        ({"prompt": "x", "n": True}, COMPLETIONS, 1),
        ({"messages": [{"role": "user", "content": "hi"}], "n": 2}, CHAT, 2),
    ],
)
def test_sequences_per_request(body: dict, endpoint: str, sequences: int) -> None:
    req = parse_request(json.dumps({"model": "m", **body}).encode(), endpoint)
    assert req.sequences == sequences


class TwoChoicePool:
    """An upstream that streams ``tokens`` tokens for each of 2 choices (as vLLM with n=2)."""

    def __init__(self, tokens: int) -> None:
        self.tokens = tokens

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return
        while (await receive()).get("more_body"):
            pass
        await send(
            {
                "type": "http.response.start",
                "status": 200,
                "headers": [(b"content-type", b"text/event-stream")],
            }
        )
        for _ in range(self.tokens):
            for i in (0, 1):
                ev = {"id": "c", "object": "text_completion", "model": MODEL,
                      "choices": [{"index": i, "text": "t", "finish_reason": None}]}  # fmt: skip
                await send({"type": "http.response.body", "body": _sse(ev), "more_body": True})
        usage = {"prompt_tokens": 1, "completion_tokens": 2 * self.tokens, "total_tokens": 0}
        tail = _sse({"id": "c", "choices": [], "usage": usage}) + b"data: [DONE]\n\n"
        await send({"type": "http.response.body", "body": tail, "more_body": False})


def _sse(ev: dict) -> bytes:
    return b"data: " + json.dumps(ev).encode() + b"\n\n"


async def test_n_choices_are_counted_whole_and_not_learned(stack):  # noqa: F811
    """usage sums the sequences, so no one length is known: progress and the class use all of
    them (an upper bound on the longest: no job below the clock it needs), and the client
    history learns nothing from it (review: the mean hid a sequence cut at max_tokens)."""

    class Spy:
        def __init__(self) -> None:
            self.observed: list = []

        async def classify(self, req):
            return ClassPrediction((1.0, 0.0, 0.0), JobClass.S)

        def observe(self, client_id, generated_tokens):
            self.observed.append((client_id, generated_tokens))

    h = await ServerHandle(TwoChoicePool(tokens=60)).start()
    stack.handles.append(h)
    stack.router.add_pool(PoolRoute("a", h.url, tp=1, capacity_tps=1.0))
    progress: list[int] = []
    real = stack.router.progress
    stack.router.progress = lambda job_id, g: (progress.append(g), real(job_id, g))
    spy = Spy()
    await stack.start_proxy(classifier=spy)
    body = {"model": MODEL, "prompt": "hi", "n": 2, "stream": True, "user": "bob"}
    st, _, raw = await _post(stack.proxy_url + "/v1/completions", body)
    assert st == 200 and raw.endswith(b"data: [DONE]\n\n")
    assert max(progress) > 60  # both sequences' events
    assert spy.observed == []
    rec = stack.records[-1]
    assert rec.generated_tokens == 120 and rec.job_class == JobClass.M  # 120 tokens: M


async def test_the_sim_pool_refuses_what_it_cannot_time(stack):  # noqa: F811
    await stack.add_pool("a")
    url = stack.handles[0].url + "/v1/completions"
    st, _, raw = await _post(url, {"model": MODEL, "prompt": "x", "n": 2})
    assert st == 400 and b"one sequence per request" in raw
    st, _, raw = await _post(url, {"model": MODEL, "prompt": "x", "max_tokens": 0})
    assert st == 400 and b"max_tokens must be at least 1" in raw


def test_image_parts_count_toward_the_prompt_estimate() -> None:
    msg = {
        "role": "user",
        "content": [
            {"type": "text", "text": "x" * 40},
            {"type": "image_url", "image_url": {"url": "data:image/png;base64,AAAA"}},
            {"type": "image_url", "image_url": {"url": "https://example.com/a.png"}},
        ],
    }
    raw = json.dumps({"model": "m", "messages": [msg]}).encode()
    req = parse_request(raw, CHAT)
    assert req.prompt_tokens_est == 10 + 4 + 2 * 576 and req.prompt_text == "x" * 40
    assert parse_request(raw, CHAT, image_tokens=0).prompt_tokens_est == 14
