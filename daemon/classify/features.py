"""What the proxy knows about a request when it arrives, in one immutable record.

The classifiers read the prompt text (for chat requests: the last user message, the turn the
reply answers, which is also what the training data holds), the text-derived length features, the
client's ``max_tokens`` (a hard bound on the output) and the client identity (history).
``prompt_tokens`` is the LLM tokenizer's count when the proxy has it; it sets the known context
class (:func:`daemon.job_classes.combine_class`) but is not a text-model feature, because the
training data counts tokens with a different (WordPiece) tokenizer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


def output_bound_field(body: Mapping[str, Any], chat: bool) -> tuple[str, Any]:
    """(field name, value) of a request's output-token bound, as vLLM reads it: on chat,
    ``max_completion_tokens`` when set (not null), else ``max_tokens``; on completions,
    ``max_tokens``."""
    if chat and body.get("max_completion_tokens") is not None:
        return "max_completion_tokens", body["max_completion_tokens"]
    return "max_tokens", body.get("max_tokens")


@dataclass(frozen=True)
class RequestFeatures:
    text: str
    prompt_tokens: int | None = None
    max_tokens: int | None = None
    endpoint: str = "/v1/completions"
    model: str | None = None
    client_id: str | None = None
    n_messages: int = 1

    @classmethod
    def from_openai_body(
        cls,
        endpoint: str,
        body: Mapping[str, Any],
        client_id: str | None = None,
        prompt_tokens: int | None = None,
    ) -> RequestFeatures:
        """Build from an OpenAI-style ``/v1/completions`` or ``/v1/chat/completions`` body."""
        messages = body.get("messages")
        n_messages = 1
        chat = isinstance(messages, Sequence) and not isinstance(messages, str)
        if chat:
            text = last_user_text(messages)
            n_messages = max(1, len(messages))
        else:
            prompt = body.get("prompt", "")
            if isinstance(prompt, list):
                prompt = prompt[0] if prompt and isinstance(prompt[0], str) else ""
            text = prompt if isinstance(prompt, str) else ""
        _, mt = output_bound_field(body, chat)
        max_tokens = int(mt) if isinstance(mt, int | float) and not isinstance(mt, bool) else None
        model = body.get("model")
        return cls(
            text=text,
            prompt_tokens=prompt_tokens,
            max_tokens=max_tokens,
            endpoint=endpoint,
            model=model if isinstance(model, str) else None,
            client_id=client_id,
            n_messages=n_messages,
        )


def _content_text(content: Any) -> str:
    if isinstance(content, str):
        return content
    if isinstance(content, Sequence):  # list of content parts
        parts = [
            p.get("text", "") for p in content if isinstance(p, Mapping) and p.get("type") == "text"
        ]
        return "\n".join(x for x in parts if isinstance(x, str))
    return ""


def last_user_text(messages: Sequence[Any]) -> str:
    """Text of the last ``user`` message; all message texts joined if there is none."""
    for m in reversed(messages):
        if isinstance(m, Mapping) and m.get("role") == "user":
            return _content_text(m.get("content"))
    return "\n".join(_content_text(m.get("content")) for m in messages if isinstance(m, Mapping))
