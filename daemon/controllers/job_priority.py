"""Job priority: the order in which a pool starts its waiting jobs (pure).

vLLM started with ``--scheduling-policy priority`` starts waiting requests by their
``priority`` field (lower first, arrival order among equals) instead of first come, first served.
When a pool has a queue, starting the jobs that need least work first lets more of them finish
quickly (shortest job first lowers the median and mean wait for the same work), and without
chunked prefill a short prompt is also prefilled before the long ones of the same engine step.
What the daemon knows when a job arrives is its prompt length (exact) and its predicted class
(docs/dvfs-and-dispatch.md, "Job priority"):

* ``fcfs``: priority 0 for every job (vLLM's default order; the proxy sends no priority);
* ``shortest_prompt``: the prompt token count;
* ``class``: the job class (S 0, M 1, L 2), arrival order within a class;
* ``class_then_prompt``: by class, then by prompt length within it.

A priority is an int in [0, ``MAX_PRIORITY``]; jobs never lose their place to a job that is
merely larger, and nothing here depends on time (no aging: vLLM keeps a request's priority).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

PriorityMode = Literal["fcfs", "shortest_prompt", "class", "class_then_prompt"]
MODES: tuple[str, ...] = ("fcfs", "shortest_prompt", "class", "class_then_prompt")

_PROMPT_SPAN = 1 << 24  # prompt tokens above this share the largest prompt priority
MAX_PRIORITY = 3 * _PROMPT_SPAN - 1


def job_priority(prompt_tokens: int, job_class: int, mode: PriorityMode) -> int:
    """The vLLM ``priority`` of one job (lower starts first)."""
    return int(job_priorities(np.array([prompt_tokens]), np.array([job_class]), mode)[0])


def job_priorities(
    prompt_tokens: np.ndarray, job_classes: np.ndarray, mode: PriorityMode
) -> np.ndarray:
    """:func:`job_priority` of many jobs (aligned int arrays; classes 0/1/2 for S/M/L)."""
    if mode == "fcfs":
        return np.zeros(np.shape(prompt_tokens), dtype=np.int64)
    p = np.minimum(np.maximum(np.asarray(prompt_tokens, dtype=np.int64), 0), _PROMPT_SPAN - 1)
    if mode == "shortest_prompt":
        return p
    c = np.minimum(np.maximum(np.asarray(job_classes, dtype=np.int64), 0), 2)
    if mode == "class":
        return c
    if mode == "class_then_prompt":
        return c * _PROMPT_SPAN + p
    raise ValueError(f"unknown job priority mode {mode!r}; choose from {', '.join(MODES)}")
