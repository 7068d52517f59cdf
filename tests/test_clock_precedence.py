"""Which clock a job runs at (controllers/clock_precedence.py)."""

from __future__ import annotations

from daemon.controllers.clock_precedence import job_clock_mhz


class _Dvfs:
    def __init__(self, mhz: int) -> None:
        self.mhz = mhz
        self.calls = 0

    def __call__(self) -> int:
        self.calls += 1
        return self.mhz


def test_dvfs_decides_when_nothing_outranks_it() -> None:
    dvfs = _Dvfs(1200)
    got = job_clock_mhz(
        safe_mode=False, lowest_mhz=997, override_mhz=None, fixed_mhz=None, dvfs_mhz=dvfs
    )
    assert got == 1200 and dvfs.calls == 1


def test_a_fixed_clock_policy_ignores_dvfs() -> None:
    dvfs = _Dvfs(1200)
    got = job_clock_mhz(
        safe_mode=False, lowest_mhz=997, override_mhz=None, fixed_mhz=1380, dvfs_mhz=dvfs
    )
    assert got == 1380 and dvfs.calls == 0


def test_the_operators_override_outranks_the_policy() -> None:
    for fixed in (None, 1380):
        dvfs = _Dvfs(1200)
        got = job_clock_mhz(
            safe_mode=False, lowest_mhz=997, override_mhz=1530, fixed_mhz=fixed, dvfs_mhz=dvfs
        )
        assert got == 1530 and dvfs.calls == 0


def test_safe_mode_outranks_the_override_and_every_policy() -> None:
    for override in (None, 1530):
        for fixed in (None, 1380):
            dvfs = _Dvfs(1200)
            got = job_clock_mhz(
                safe_mode=True,
                lowest_mhz=997,
                override_mhz=override,
                fixed_mhz=fixed,
                dvfs_mhz=dvfs,
            )
            assert got == 997 and dvfs.calls == 0
