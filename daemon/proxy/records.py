"""What the proxy records per request (handed to a recorder callback: ``coolserve run`` turns it
into the request metrics, ``daemon.metrics``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from daemon.job_classes import JobClass


@dataclass(frozen=True, slots=True)
class RequestRecord:
    job_id: str
    endpoint: str  # "completions" | "chat"
    model: str
    stream: bool
    status: int  # HTTP status the client got (200 also for a stream that ended in an error event)
    ok: bool  # answered completely without error
    job_class: JobClass | None  # class at the end (may have grown while streaming)
    predicted_class: JobClass | None  # class the classifier gave
    pool_id: str | None  # the pool that served (the retry pool after a retry)
    prompt_tokens: int  # from the response's usage; the estimate when none came
    generated_tokens: int  # from usage; the streamed-event count when none came
    usage_reported: bool  # whether the token counts came from the upstream's usage
    ttft_s: float | None  # arrival -> first byte of the answer (None: none came)
    e2e_s: float  # arrival -> last byte
    arrival_s: float  # proxy clock (time.monotonic)
    retried: bool
    clock_mhz: float | None  # clock the job was admitted with
    error: str | None = None  # short reason when not ok (e.g. "client_disconnected")


Recorder = Callable[[RequestRecord], None]
