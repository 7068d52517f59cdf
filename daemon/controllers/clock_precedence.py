"""Which clock a job runs at: safety, then the operator's override, then the policy (pure).

In this order: while safe mode holds, the lowest profiled clock (thermal limits outrank DVFS
and every override); an operator's clock override (``PUT /overrides``, snapped to a supported
clock); the fixed clock of a policy without DVFS (baseline, best-static); otherwise the DVFS
decision (eq. 10: the lowest clock that keeps the job within its class bound and the GPU under
its temperature bound). The DVFS decision is only asked for when it is the one that applies.
"""

from __future__ import annotations

from collections.abc import Callable


def job_clock_mhz(
    *,
    safe_mode: bool,
    lowest_mhz: int,
    override_mhz: int | None,
    fixed_mhz: int | None,
    dvfs_mhz: Callable[[], int],
) -> int:
    """Clock (MHz) for a job: ``lowest_mhz`` in safe mode, else ``override_mhz``, else
    ``fixed_mhz`` (a policy with a fixed clock), else ``dvfs_mhz()``."""
    if safe_mode:
        return lowest_mhz
    if override_mhz is not None:
        return override_mhz
    if fixed_mhz is not None:
        return fixed_mhz
    return dvfs_mhz()
