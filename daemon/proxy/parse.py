"""Parse and check an OpenAI completion / chat request body (just what the proxy needs).

The body is decoded once with :func:`json.loads`; only the fields the proxy routes on are
checked (``model``, ``prompt`` / ``messages``, ``stream``, ``stream_options``, ``max_tokens``).
Everything else is passed through untouched for vLLM to validate.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from daemon.classify.features import output_bound_field
from daemon.proxy.errors import bad_request

COMPLETIONS = "completions"
CHAT = "chat"
CHARS_PER_TOKEN = 4.0  # prompt-token estimate for text before a tokenizer sees it
# Prompt tokens of one image part (``image_url`` / ``input_image``) before the model's own
# processor sees it: LLaVA-1.5's 24 x 24 patches (``proxy.image_tokens_est``).
IMAGE_TOKENS_EST = 576
_IMAGE_PARTS = frozenset({"image_url", "input_image", "image"})


@dataclass(slots=True)
class ParsedRequest:
    endpoint: str  # COMPLETIONS | CHAT
    body: dict[str, Any]
    raw: bytes
    model: str
    stream: bool
    client_wants_usage: bool  # stream_options.include_usage asked by the client
    max_tokens: int | None
    prompt_text: str  # for the classifier (joined message contents for chat)
    prompt_tokens_est: int
    client_id: str | None  # the OpenAI ``user`` field, if any
    sequences: int = 1  # output sequences generated together: n (choices) x prompts in a batch


def _content(content: Any) -> tuple[str, int]:
    """(text, image parts) of a message's content: a string or a list of parts."""
    if isinstance(content, str):
        return content, 0
    if isinstance(content, list):
        parts, images = [], 0
        for p in content:
            if isinstance(p, dict):
                if isinstance(p.get("text"), str):
                    parts.append(p["text"])
                elif p.get("type") in _IMAGE_PARTS:
                    images += 1
        return "\n".join(parts), images
    return "", 0


def _prompt(body: dict[str, Any]) -> tuple[str, int]:
    p = body.get("prompt")
    if isinstance(p, str):
        return p, max(1, round(len(p) / CHARS_PER_TOKEN))
    if isinstance(p, list) and p:
        if all(isinstance(x, str) for x in p):
            text = "\n".join(p)
            return text, max(1, round(len(text) / CHARS_PER_TOKEN))
        if all(isinstance(x, int) and not isinstance(x, bool) for x in p):
            return "", len(p)
        if all(isinstance(x, list) and all(isinstance(t, int) for t in x) for x in p):
            return "", sum(len(x) for x in p)
    raise bad_request(
        "'prompt' must be a string, a list of strings or a list of token ids", param="prompt"
    )


def _messages(body: dict[str, Any], image_tokens: int) -> tuple[str, int]:
    msgs = body.get("messages")
    if not isinstance(msgs, list) or not msgs:
        raise bad_request("'messages' must be a non-empty list", param="messages")
    texts, images = [], 0
    for i, m in enumerate(msgs):
        if not isinstance(m, dict) or not isinstance(m.get("role"), str):
            raise bad_request(
                f"messages[{i}] must be an object with a string 'role'", param="messages"
            )
        text, n = _content(m.get("content"))
        texts.append(text)
        images += n
    text = "\n".join(texts)
    est = round(len(text) / CHARS_PER_TOKEN) + 4 * len(msgs) + images * image_tokens
    return text, max(1, est)


def parse_request(raw: bytes, endpoint: str, image_tokens: int = IMAGE_TOKENS_EST) -> ParsedRequest:
    """Decode and check a request body; raises ``ProxyError`` (400) with a clear message.

    ``image_tokens``: prompt tokens estimated per image part of a chat message."""
    try:
        body = json.loads(raw)
    except (ValueError, RecursionError):
        raise bad_request("request body is not valid JSON") from None
    if not isinstance(body, dict):
        raise bad_request("request body must be a JSON object")
    model = body.get("model")
    if not isinstance(model, str) or not model:
        raise bad_request("field 'model' is required and must be a non-empty string", "model")
    stream = body.get("stream", False)
    if stream is None:
        stream = False
    if not isinstance(stream, bool):
        raise bad_request("'stream' must be a boolean", param="stream")
    opts = body.get("stream_options")
    if opts is not None and not isinstance(opts, dict):
        raise bad_request("'stream_options' must be an object", param="stream_options")
    wants_usage = bool(opts.get("include_usage")) if opts else False
    key, mt = output_bound_field(body, chat=endpoint == CHAT)
    if isinstance(mt, float) and mt.is_integer():  # 50.0: vLLM's (pydantic) int field takes it
        mt = int(mt)
    if mt is not None and (not isinstance(mt, int) or isinstance(mt, bool) or mt < 0):
        raise bad_request(f"'{key}' must be a non-negative integer", param=key)
    if endpoint == CHAT:
        text, ntok = _messages(body, image_tokens)
    else:
        text, ntok = _prompt(body)
    user = body.get("user")
    n = body.get("n")
    choices = n if isinstance(n, int) and not isinstance(n, bool) and n >= 1 else 1
    p = body.get("prompt") if endpoint == COMPLETIONS else None
    prompts = len(p) if isinstance(p, list) and p and not isinstance(p[0], int) else 1
    return ParsedRequest(
        endpoint=endpoint,
        body=body,
        raw=raw,
        model=model,
        stream=stream,
        client_wants_usage=wants_usage,
        max_tokens=mt,
        prompt_text=text,
        prompt_tokens_est=ntok,
        client_id=user if isinstance(user, str) else None,
        sequences=choices * prompts,
    )


def upstream_body(
    req: ParsedRequest, priority: int | None = None, honor_client_priority: bool = True
) -> bytes:
    """The body sent upstream: unchanged, except that streams always ask for the usage chunk
    and that ``priority`` (vLLM's request priority, an int) is set when given, unless the
    client set one and ``honor_client_priority``."""
    if priority is not None and honor_client_priority and "priority" in req.body:
        priority = None
    usage = req.stream and not req.client_wants_usage
    if not usage and priority is None:
        return req.raw
    if not usage and "priority" not in req.body:
        # the common case: splice the key in front instead of re-encoding the whole body
        raw = req.raw.lstrip()
        return b'{"priority":%d,' % int(priority) + raw[1:]  # type: ignore[arg-type]
    body = dict(req.body)
    if usage:
        opts = dict(body.get("stream_options") or {})
        opts["include_usage"] = True
        body["stream_options"] = opts
    if priority is not None:
        body["priority"] = int(priority)
    return json.dumps(body, separators=(",", ":")).encode()
