import numpy as np
import pytest

from daemon.core.job_path import JobPath, NoPoolAvailable
from daemon.job_classes import JobClass

CLOCK = {JobClass.S: 1005, JobClass.M: 1200, JobClass.L: 1400}


def make(min_hold_s=0.0):
    applied: list[tuple[str, int]] = []
    jp = JobPath(
        decide_clock=lambda tp, c, off: CLOCK[c],
        set_pool_clock=lambda p, mhz: applied.append((p.pool_id, mhz)),
        min_hold_s=min_hold_s,
        hysteresis_mhz=0.0,
        idle_clock_mhz=1005,
    )
    return jp, applied


def test_no_pool_is_a_typed_error():
    jp, _ = make()
    with pytest.raises(NoPoolAvailable):
        jp.admit(1, JobClass.S, 0.0)
    jp.add_pool("a", 8, tuple(range(8)), 100.0)  # starting, not ready
    with pytest.raises(NoPoolAvailable):
        jp.admit(1, JobClass.S, 0.0)


def test_capacity_proportional_and_pool_clock_is_max_of_jobs():
    jp, applied = make()
    jp.add_pool("big", 8, tuple(range(8)), 300.0)
    jp.add_pool("small", 2, (8, 9), 100.0)
    jp.set_ready("big", 0.0)
    jp.set_ready("small", 0.0)
    pools = [jp.admit(i, JobClass.S, 0.0).pool_id for i in range(8)]
    assert pools.count("big") == 6 and pools.count("small") == 2
    # an L job on 'big' raises its clock at once; finishing it lowers it again
    adm = jp.admit(100, JobClass.L, 1.0)
    assert jp.pools[adm.pool_id].clock_mhz == 1400
    jp.finish(100, 2.0)
    jp.tick(3.0)
    assert jp.pools[adm.pool_id].clock_mhz == 1005
    assert (adm.pool_id, 1400) in applied


def test_draining_pool_gets_no_new_jobs_but_finishes_old_ones():
    jp, _ = make()
    jp.add_pool("a", 4, (0, 1, 2, 3), 100.0)
    jp.add_pool("b", 4, (4, 5, 6, 7), 100.0)
    jp.set_ready("a", 0.0)
    jp.set_ready("b", 0.0)
    first = [jp.admit(i, JobClass.M, 0.0).pool_id for i in range(4)]
    assert set(first) == {"a", "b"}
    jp.set_draining("a")
    assert all(jp.admit(10 + i, JobClass.M, 1.0).pool_id == "b" for i in range(5))
    for i in range(4):
        jp.finish(i, 2.0)
    assert jp.pools["a"].in_flight == 0


def test_reclassify_raises_clock_immediately():
    jp, _ = make(min_hold_s=100.0)
    jp.add_pool("a", 2, (0, 1), 100.0)
    jp.set_ready("a", 0.0)
    jp.admit(1, JobClass.S, 0.0)
    assert jp.pools["a"].clock_mhz == 1005
    assert jp.reclassify(1, JobClass.L, 5.0) == 1400
    assert jp.pools["a"].clock_mhz == 1400
    assert jp.reclassify(1, JobClass.M, 6.0) is None  # never lowers


def test_retry_excludes_failed_pool():
    jp, _ = make()
    for name in ("a", "b"):
        jp.add_pool(name, 2, (0, 1) if name == "a" else (2, 3), 100.0)
        jp.set_ready(name, 0.0)
    for i in range(6):
        assert jp.admit(i, JobClass.S, 0.0, exclude="a").pool_id == "b"


def _two_pools(min_hold_s: float = 0.0) -> tuple[JobPath, list[tuple[str, int]]]:
    jp, applied = make(min_hold_s)
    for pid, gpus in (("a", tuple(range(8))), ("b", tuple(range(8, 16)))):
        jp.add_pool(pid, 8, gpus, 100.0)
        jp.set_ready(pid, 0.0)
    return jp, applied


def test_batch_reclassification_equals_single_reclassification():
    """The dry run's batch path raises the same pool clocks as the proxy's job-by-job path."""
    single, batch = _two_pools(min_hold_s=30.0), _two_pools(min_hold_s=30.0)
    (a, _), (b, _) = single, batch
    classes = [JobClass.S] * 6 + [JobClass.M] * 2
    for i, c in enumerate(classes):
        a.admit(i, c, 0.0)
    b.admit_batch(np.arange(len(classes)), np.array([int(c) for c in classes]), 0.0)
    raised = {1: JobClass.M, 2: JobClass.L, 6: JobClass.L, 7: JobClass.M}  # 7: no change
    for j, c in raised.items():
        a.reclassify(j, c, 5.0)
    rose = b.reclassify_batch(
        np.array(list(raised)), np.array([int(c) for c in raised.values()]), 5.0
    )
    assert rose == 3  # job 7 was M already
    assert {p: e.clock_mhz for p, e in a.pools.items()} == {
        p: e.clock_mhz for p, e in b.pools.items()
    }
    assert max(e.clock_mhz for e in b.pools.values()) == CLOCK[JobClass.L]
    # the raised jobs finish: their pools hold the higher clock, then drop as the single path
    for j in range(len(classes)):
        a.finish(j, 10.0)
    b.finish_batch(np.arange(len(classes)), 10.0)
    a.tick(41.0)
    b.tick(41.0)
    assert {p: e.clock_mhz for p, e in a.pools.items()} == {
        p: e.clock_mhz for p, e in b.pools.items()
    }
    assert all(e.clock_mhz == CLOCK[JobClass.S] for e in b.pools.values())


def test_batch_reclassification_skips_finished_jobs_and_never_lowers():
    jp, _ = _two_pools()
    jp.admit_batch(np.arange(4), np.full(4, int(JobClass.L)), 0.0)
    jp.finish_batch(np.array([0]), 1.0)
    assert jp.reclassify_batch(np.array([0, 1]), np.array([2, 0]), 2.0) == 0
    assert max(e.clock_mhz for e in jp.pools.values()) == CLOCK[JobClass.L]
