"""Online reclassification of a streaming job whose output outgrows its predicted class.

A job predicted S that has streamed 100 tokens cannot be S any more (S < 100 generated); one
predicted M that reaches 350 is L. The proxy counts streamed tokens and asks the
:class:`Reclassifier`; a raised class lets the DVFS layer raise the job's clock. Classes only
ever go up (a job cannot become shorter than what it already produced).
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.job_classes import (
    DEFAULT_THRESHOLDS,
    ClassThresholds,
    JobClass,
    combine_class,
    generated_class,
)


def outgrown_class(
    predicted_gen: JobClass, generated_so_far: int, t: ClassThresholds = DEFAULT_THRESHOLDS
) -> JobClass:
    """Generated-length class after ``generated_so_far`` tokens: at least the observed class."""
    return max(JobClass(predicted_gen), generated_class(generated_so_far, t))


@dataclass
class _Job:
    context_tokens: int
    gen_class: JobClass
    job_class: JobClass


class Reclassifier:
    """Tracks jobs in flight; :meth:`on_tokens` returns the new job class when it is raised."""

    def __init__(self, thresholds: ClassThresholds = DEFAULT_THRESHOLDS) -> None:
        self.t = thresholds
        self._jobs: dict[str, _Job] = {}

    def start(self, job_id: str, context_tokens: int, predicted_gen: JobClass) -> JobClass:
        """Register a job; returns its initial job class (context combined with prediction)."""
        jc = combine_class(context_tokens, predicted_gen, self.t)
        self._jobs[job_id] = _Job(context_tokens, JobClass(predicted_gen), jc)
        return jc

    def on_tokens(self, job_id: str, generated_so_far: int) -> JobClass | None:
        """Report the job's generated-token count; the raised job class, or None if unchanged."""
        job = self._jobs.get(job_id)
        if job is None:
            raise KeyError(f"job {job_id!r} was not started in the reclassifier")
        g = outgrown_class(job.gen_class, generated_so_far, self.t)
        if g == job.gen_class:
            return None
        job.gen_class = g
        jc = combine_class(job.context_tokens, g, self.t)
        if jc == job.job_class:
            return None
        job.job_class = jc
        return jc

    def job_class(self, job_id: str) -> JobClass:
        return self._jobs[job_id].job_class

    def finish(self, job_id: str) -> JobClass | None:
        """Forget a finished job; returns its last job class (None if unknown)."""
        job = self._jobs.pop(job_id, None)
        return None if job is None else job.job_class

    def __len__(self) -> int:
        return len(self._jobs)
