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
