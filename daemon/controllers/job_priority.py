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

Without aging a priority is an int in [0, ``MAX_PRIORITY``] and jobs never lose their place to a
job that is merely larger; but a long prompt can then wait behind shorter ones for as long as
they keep arriving. vLLM keeps a request's priority, so aging is built into the value: with
``aging_per_s`` = a > 0 the priority is the mode's value + round(a x arrival time in s), so a
job is overtaken only by jobs that arrive less than (its value - theirs) / a seconds after it
(a 4,000-token prompt at a = 100: by shorter prompts of the next 40 s at most). Arrival times
are the daemon clock's (any origin: only differences matter; values stay below 2^53).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

PriorityMode = Literal["fcfs", "shortest_prompt", "class", "class_then_prompt"]
MODES: tuple[str, ...] = ("fcfs", "shortest_prompt", "class", "class_then_prompt")

_PROMPT_SPAN = 1 << 24  # prompt tokens above this share the largest prompt priority
MAX_PRIORITY = 3 * _PROMPT_SPAN - 1


def job_priority(
    prompt_tokens: int,
    job_class: int,
    mode: PriorityMode,
    arrival_s: float = 0.0,
    aging_per_s: float = 0.0,
) -> int:
    """The vLLM ``priority`` of one job (lower starts first)."""
    one = job_priorities(
        np.array([prompt_tokens]), np.array([job_class]), mode, np.array([arrival_s]), aging_per_s
    )
    return int(one[0])


def job_priorities(
    prompt_tokens: np.ndarray,
    job_classes: np.ndarray,
    mode: PriorityMode,
    arrival_s: np.ndarray | None = None,
    aging_per_s: float = 0.0,
) -> np.ndarray:
    """:func:`job_priority` of many jobs (aligned arrays; classes 0/1/2 for S/M/L; arrival
    times in s, needed when ``aging_per_s`` > 0)."""
    if mode == "fcfs":
        return np.zeros(np.shape(prompt_tokens), dtype=np.int64)
    if mode == "shortest_prompt":
        base = _prompt(prompt_tokens)
    elif mode == "class":
        base = _job_class(job_classes)
    elif mode == "class_then_prompt":
        base = _job_class(job_classes) * _PROMPT_SPAN + _prompt(prompt_tokens)
    else:
        raise ValueError(f"unknown job priority mode {mode!r}; choose from {', '.join(MODES)}")
    if aging_per_s > 0.0:
        if arrival_s is None:
            raise ValueError("aging needs the jobs' arrival times")
        base = base + np.rint(aging_per_s * np.asarray(arrival_s, dtype=float)).astype(np.int64)
    return base


def _prompt(prompt_tokens: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(np.asarray(prompt_tokens, dtype=np.int64), 0), _PROMPT_SPAN - 1)


def _job_class(job_classes: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(np.asarray(job_classes, dtype=np.int64), 0), 2)
