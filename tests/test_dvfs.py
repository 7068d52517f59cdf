"""DVFS (eq. 10): enumeration vs MILP equivalence, tie-breaks, infeasible fallback, offsets."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.controllers.dvfs import (
    DvfsDecision,
    DvfsPolicy,
    DvfsRows,
    decide_clock,
    decide_clock_milp,
    decide_for_job,
    temperature_offset_c,
)
from daemon.job_classes import JobClass

# Paper Table II (TP2), the 3047-token (L) trace.
CLOCKS = (1000, 1200, 1400, 1600, 1800)
LAT_L = (4.169, 3.811, 3.780, 3.732, 3.712)
POW_L = (87.71, 169.41, 204.46, 209.13, 219.99)
TMP_L = (42.0, 43.0, 45.0, 46.0, 47.0)
# 935-token (S) trace: power is not monotone in clock (1800 MHz draws less than 1400/1600).
LAT_S = (3.546, 3.487, 3.466, 3.465, 3.463)
POW_S = (67.17, 77.66, 163.87, 164.17, 156.58)
TMP_S = (40.0, 40.0, 43.0, 43.0, 43.0)


def both(*rows, **kw) -> tuple[DvfsDecision, DvfsDecision]:
    return decide_clock(*rows, **kw), decide_clock_milp(*rows, **kw)


def test_loose_bounds_pick_lowest_power() -> None:
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=5.0, temp_max_c=55.0)
    assert a == b
    assert (a.clock_mhz, a.feasible, a.power_w, a.latency_s) == (1000, True, 87.71, 4.169)


def test_latency_bound_forces_a_faster_clock() -> None:
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.79, temp_max_c=55.0)
    assert a == b and a.clock_mhz == 1400 and a.feasible


def test_non_monotone_power_picks_the_cheaper_fast_clock() -> None:
    # Needs latency <= 3.464 s: only 1800 MHz qualifies.
    a, b = both(CLOCKS, LAT_S, POW_S, TMP_S, latency_max_s=3.464, temp_max_c=55.0)
    assert a == b and a.clock_mhz == 1800
    # <= 3.466 s: 1400, 1600, 1800 qualify; 1800 draws least power.
    a, b = both(CLOCKS, LAT_S, POW_S, TMP_S, latency_max_s=3.466, temp_max_c=55.0)
    assert a == b and a.clock_mhz == 1800 and a.power_w == 156.58


def test_bound_is_inclusive() -> None:
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.811, temp_max_c=43.0)
    assert a == b and a.clock_mhz == 1200 and a.feasible


def test_temperature_bound_excludes_hot_clocks() -> None:
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.74, temp_max_c=46.0)
    assert a == b and a.clock_mhz == 1600
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.74, temp_max_c=45.9)
    assert a == b and not a.feasible


def test_temperature_offset_shifts_the_thermal_bound() -> None:
    a = decide_clock(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.79, temp_max_c=46.0)
    assert a.clock_mhz == 1400 and a.temp_c == 45.0
    hot = decide_clock(
        CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.79, temp_max_c=46.0, temp_offset_c=1.5
    )
    assert not hot.feasible and hot.temp_c == pytest.approx(48.5)
    m = decide_clock_milp(
        CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.79, temp_max_c=46.0, temp_offset_c=1.5
    )
    assert m == hot
    cool = decide_clock(
        CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=3.70, temp_max_c=46.0, temp_offset_c=-2.0
    )
    assert not cool.feasible  # no clock is fast enough, whatever the temperature


def test_infeasible_returns_fastest_with_reason_never_raises() -> None:
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=1.0, temp_max_c=55.0)
    assert a == b
    assert not a.feasible and a.clock_mhz == 1800 and a.latency_s == 3.712
    assert "no clock meets latency" in a.reason
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=5.0, temp_max_c=30.0)
    assert a == b and not a.feasible and a.clock_mhz == 1800
    assert "exceed temperature" in a.reason


def test_unbounded_and_nan_bounds() -> None:
    inf = float("inf")
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=inf, temp_max_c=inf)
    assert a == b and a.clock_mhz == 1000 and a.feasible
    a, b = both(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=-inf, temp_max_c=inf)
    assert a == b and not a.feasible and a.clock_mhz == 1800
    with pytest.raises(ValueError, match="latency bound"):
        decide_clock(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=float("nan"), temp_max_c=50.0)


def test_safest_tie_on_latency_prefers_cooler_then_lower_clock() -> None:
    clocks, lat, pw = (1000, 1200, 1400), (3.0, 2.0, 2.0), (50.0, 60.0, 70.0)
    a, b = both(clocks, lat, pw, (40.0, 48.0, 47.0), latency_max_s=1.0, temp_max_c=90.0)
    assert a == b and a.clock_mhz == 1400
    a, b = both(clocks, lat, pw, (40.0, 47.0, 47.0), latency_max_s=1.0, temp_max_c=90.0)
    assert a == b and a.clock_mhz == 1200


def test_power_ties_break_on_latency_then_clock() -> None:
    clocks = (1000, 1200, 1400, 1600)
    pw = (100.0, 100.0, 100.0, 100.0)
    a, b = both(clocks, (3.0, 2.5, 2.5, 2.6), pw, (40.0,) * 4, latency_max_s=9.0, temp_max_c=90.0)
    assert a == b and a.clock_mhz == 1200
    # Sub-quantum differences are ties for both solvers (1 mW, 10 us).
    a, b = both(
        clocks, (2.5, 2.5 + 1e-7, 2.5, 2.5), (100.0 + 1e-5, 100.0, 100.0, 100.2), (40.0,) * 4,
        latency_max_s=9.0, temp_max_c=90.0,
    )  # fmt: skip
    assert a == b and a.clock_mhz == 1000


def test_rows_preserve_input_order_and_validate() -> None:
    r = DvfsRows(CLOCKS[::-1], LAT_L[::-1], POW_L[::-1], TMP_L[::-1])
    assert r.clocks_mhz == CLOCKS[::-1] and r.row_of(1400) == 2 and len(r) == 5
    assert r.decide(5.0, 55.0).clock_mhz == 1000
    with pytest.raises(ValueError, match="distinct"):
        DvfsRows((1000, 1000), (1.0, 1.0), (1.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="length"):
        DvfsRows((1000, 1200), (1.0,), (1.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="at least one"):
        DvfsRows((), (), (), ())
    with pytest.raises(ValueError, match="finite"):
        DvfsRows((1000,), (float("nan"),), (1.0,), (1.0,))


def test_temperature_offset_helper_interpolates() -> None:
    assert temperature_offset_c(50.0, CLOCKS, TMP_L, 1400) == pytest.approx(5.0)
    assert temperature_offset_c(50.0, CLOCKS, TMP_L, 1300) == pytest.approx(6.0)
    assert temperature_offset_c(50.0, CLOCKS, TMP_L, 900) == pytest.approx(8.0)
    assert temperature_offset_c(50.0, CLOCKS, TMP_L, 1530) == pytest.approx(4.35)


@pytest.mark.parametrize("solver", ["cbc", "highs"])
def test_each_milp_backend_agrees(solver: str) -> None:
    for lmax in (5.0, 3.79, 3.74, 3.0):
        for tmax in (55.0, 45.0, 41.0):
            a = decide_clock(CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=lmax, temp_max_c=tmax)
            b = decide_clock_milp(
                CLOCKS, LAT_L, POW_L, TMP_L, latency_max_s=lmax, temp_max_c=tmax, solver=solver
            )
            assert a == b


# --- property: the two solvers return the same decision on every table ---------------------

_pool = st.sampled_from


@st.composite
def tables(draw: st.DrawFn):
    n = draw(st.integers(1, 7))
    clocks = draw(st.lists(st.integers(100, 2100), min_size=n, max_size=n, unique=True))
    # Small value pools force exact ties; free floats and +-1 quantum neighbours stress rounding.
    p0 = draw(st.floats(0, 1000))
    l0 = draw(st.floats(1e-3, 120))
    t0 = draw(st.floats(20, 95))
    pw = draw(st.lists(st.one_of(_pool([100.0, 150.5, p0, p0 + 1e-3, p0 + 4e-4]),
                                 st.floats(0, 1000)), min_size=n, max_size=n))  # fmt: skip
    lat = draw(st.lists(st.one_of(_pool([3.5, l0, l0 + 1e-5, l0 - 1e-5, 60.0]),
                                  st.floats(1e-3, 120)), min_size=n, max_size=n))  # fmt: skip
    tmp = draw(st.lists(st.one_of(_pool([45.0, t0, t0 + 1e-3]), st.floats(20, 95)),
                        min_size=n, max_size=n))  # fmt: skip
    lmax = draw(st.one_of(_pool(lat), _pool([l0, l0 + 1e-5, l0 - 1e-5]), st.floats(0, 130)))
    tmax = draw(st.one_of(_pool(tmp), st.floats(15, 100)))
    off = draw(st.one_of(_pool([0.0, 2.5, -1.0]), st.floats(-10, 10)))
    return clocks, lat, pw, tmp, lmax, tmax, off


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables(), st.sampled_from(["cbc", "highs"]))
def test_property_milp_equals_enumeration(table, solver: str) -> None:
    clocks, lat, pw, tmp, lmax, tmax, off = table
    kw = {"latency_max_s": lmax, "temp_max_c": tmax, "temp_offset_c": off}
    a = decide_clock(clocks, lat, pw, tmp, **kw)
    b = decide_clock_milp(clocks, lat, pw, tmp, solver=solver, **kw)
    assert a == b
    # The decision is optimal under the stated order (brute force on the quantized data).
    q = [
        (round(p * 1e3), round(la * 1e5), c, round(t * 1e3))
        for c, la, p, t in zip(clocks, lat, pw, tmp, strict=True)
    ]
    lb, tb = round(lmax * 1e5), round(tmax * 1e3) - round(off * 1e3)
    feas = [r for r in q if r[1] <= lb and r[3] <= tb]
    if feas:
        assert a.feasible and a.clock_mhz == min(feas)[2]
    else:
        assert not a.feasible and a.clock_mhz == min(q, key=lambda r: (r[1], r[3], r[2]))[2]


# --- profile convenience ------------------------------------------------------------------


def test_policy_on_shipped_profile_matches_milp() -> None:
    profile = pytest.importorskip("daemon.profile").load_default_profile()
    pol = DvfsPolicy(profile)
    for tp in profile.tps:
        for cls in JobClass:
            for tmax in (55.0, 44.0, 38.0):
                a = pol.decide(tp, cls, tmax)
                assert a == pol.decide_milp(tp, cls, tmax)
                assert a == decide_for_job(profile, tp, cls, temp_max_c=tmax)
                assert a.clock_mhz in profile.clocks_mhz
    assert pol.latency_bound_s(JobClass.S) == profile.latency_bound_s[JobClass.S]
    with pytest.raises(KeyError, match="TP3"):
        pol.rows(3, JobClass.S)
    with pytest.raises(ValueError, match="solver"):
        decide_for_job(profile, 2, JobClass.S, temp_max_c=55.0, solver="magic")  # type: ignore[arg-type]


def test_policy_with_clock_map_returns_applied_clocks() -> None:
    profile = pytest.importorskip("daemon.profile").load_default_profile()
    from daemon.controllers.clock_map import build_clock_map, v100_sxm2_clocks_mhz

    cm = build_clock_map(profile.clocks_mhz, v100_sxm2_clocks_mhz())
    pol = DvfsPolicy(profile, cm)
    tight = pol.decide(2, JobClass.L, 55.0, latency_max_s=3.5)
    assert not tight.feasible and tight.clock_mhz == 1530  # 1600/1800 collapse onto 1530
    assert tight.latency_s == profile.dvfs_table(2, JobClass.L).latency_s[3]  # the 1600 row
    ok = decide_for_job(profile, 2, JobClass.L, temp_max_c=55.0, clock_map=cm, solver="milp")
    assert ok.clock_mhz == 997 and ok.feasible
    with pytest.raises(ValueError, match="differ"):
        DvfsPolicy(profile, build_clock_map((1000, 1500), v100_sxm2_clocks_mhz()))
