"""A live runtime on a dry-run composition, for tests that drive the daemon through its API."""

from __future__ import annotations

from typing import Any

from daemon.core.policy import policy_by_name
from daemon.live import LiveRuntime


def dry_runtime(comp: Any, policy: str = "coolserve", tokens_per_s: float = 500.0, **kw: Any):
    """``LiveRuntime`` of ``comp`` (composed with ``dry_run=True``) under ``policy``, with a
    constant forecast of ``tokens_per_s``."""
    return LiveRuntime(
        comp.cfg,
        policy_by_name(policy),
        comp,
        dry_run=True,
        forecast=lambda now_s, h: (tokens_per_s * h, "test-constant"),
        **kw,
    )
