"""Clock mapping: clamp, snap down, de-duplicate, ratio mode, V100 clock list."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from daemon.controllers.clock_map import (
    V100_SXM2_DEFAULT_APP_MHZ,
    V100_SXM2_MAX_MHZ,
    build_clock_map,
    snap_down_mhz,
    stepped_clocks_mhz,
    v100_sxm2_clocks_mhz,
)

PAPER = (1000, 1200, 1400, 1600, 1800)


def test_v100_list_is_realistic() -> None:
    c = v100_sxm2_clocks_mhz()
    assert c[0] == V100_SXM2_MAX_MHZ == 1530 and c[-1] == 135 and len(c) == 187
    assert list(c) == sorted(c, reverse=True)
    assert c[:5] == (1530, 1522, 1515, 1507, 1500)
    assert V100_SXM2_DEFAULT_APP_MHZ in c and 1290 in c
    steps = {a - b for a, b in itertools.pairwise(c)}
    assert steps == {7, 8}


def test_paper_levels_on_v100_snap_down_and_collapse() -> None:
    m = build_clock_map(PAPER, v100_sxm2_clocks_mhz())
    assert [lv.applied_mhz for lv in m.levels] == [997, 1200, 1395, 1530, 1530]
    assert m.applied_mhz == (997, 1200, 1395, 1530)
    # 1600 and 1800 collapse on 1530; the 1600 row (closest to 1530) represents it.
    assert m.source_index == (0, 1, 2, 3)
    assert m.collapse([1, 2, 3, 4, 5]) == (1.0, 2.0, 3.0, 4.0)
    assert m.applied_for(1800) == 1530
    text = "\n".join(m.describe())
    assert "requested 1800 MHz -> applied 1530 MHz (clamped to device max 1530 MHz)" in text
    assert "requested 1200 MHz -> applied 1200 MHz (exact)" in text
    assert "levels [1600, 1800] MHz collapse onto 1530 MHz; using the row measured at 1600" in text
    rows = m.dvfs_rows([4.1, 3.8, 3.7, 3.6, 3.5], [80, 160, 200, 210, 220], [42, 43, 45, 46, 47])
    assert rows.clocks_mhz == (997, 1200, 1395, 1530)
    assert rows.latency_s == (4.1, 3.8, 3.7, 3.6) and rows.power_w[-1] == 210.0


def test_below_minimum_is_raised_and_order_of_supported_list_is_irrelevant() -> None:
    m = build_clock_map((100, 140, 1530), list(reversed(v100_sxm2_clocks_mhz())))
    assert [lv.applied_mhz for lv in m.levels] == [135, 135, 1530]
    assert "raised to device min 135 MHz" in m.levels[0].note
    # 140 is closer to 135 than 100 is: its row represents 135.
    assert m.source_index[0] == 1


def test_ratio_mode_scales_top_level_to_device_max() -> None:
    m = build_clock_map(PAPER, v100_sxm2_clocks_mhz(), mode="ratio")
    assert m.ratio == pytest.approx(1530 / 1800)
    assert [lv.applied_mhz for lv in m.levels] == [847, 1020, 1185, 1357, 1530]
    assert len(m.applied_mhz) == 5
    m2 = build_clock_map(PAPER, v100_sxm2_clocks_mhz(), mode="ratio", ratio=0.5)
    assert [lv.applied_mhz for lv in m2.levels] == [495, 600, 697, 795, 900]


def test_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="distinct"):
        build_clock_map((1000, 1000), (1000,))
    with pytest.raises(ValueError, match="no supported"):
        build_clock_map((1000,), ())
    with pytest.raises(ValueError, match="ratio applies only"):
        build_clock_map((1000,), (1000,), ratio=0.5)
    with pytest.raises(ValueError, match="mode"):
        build_clock_map((1000,), (1000,), mode="nearest")  # type: ignore[arg-type]
    with pytest.raises(KeyError):
        build_clock_map((1000,), (1000,)).applied_for(1200)
    with pytest.raises(ValueError, match="rows"):
        build_clock_map((1000,), (1000,)).collapse([1.0, 2.0])


def test_stepped_clock_generator() -> None:
    assert stepped_clocks_mhz(100, 130, 10) == (130, 120, 110, 100)
    assert stepped_clocks_mhz(100, 125, 10) == (125, 120, 110, 100)


@given(
    st.lists(st.integers(50, 3000), min_size=1, max_size=8, unique=True),
    st.lists(st.integers(100, 2000), min_size=1, max_size=40, unique=True),
)
def test_property_applied_is_supported_and_nearest_below(req: list[int], sup: list[int]) -> None:
    m = build_clock_map(req, sup)
    asc = sorted(sup)
    for lv in m.levels:
        assert lv.applied_mhz in sup
        below = [s for s in asc if s <= lv.requested_mhz]
        assert lv.applied_mhz == (below[-1] if below else asc[0])
        assert lv.applied_mhz == snap_down_mhz(lv.requested_mhz, asc)
    assert list(m.applied_mhz) == sorted(set(lv.applied_mhz for lv in m.levels))
    for a, src in zip(m.applied_mhz, m.source_index, strict=True):
        assert m.levels[src].applied_mhz == a
        group = [lv.requested_mhz for lv in m.levels if lv.applied_mhz == a]
        best = min(abs(r - a) for r in group)
        assert abs(m.levels[src].requested_mhz - a) == best
