"""The daemon's observed-demand buckets: complete steps, incremental reads, bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.config import config_from_mapping
from daemon.core.demand import DemandHistory
from daemon.core.forecast_source import HistoryForecaster


def test_complete_steps_fill_quiet_buckets_with_zero_and_skip_the_open_one() -> None:
    h = DemandHistory(600.0)
    h.observe(10.0, 100.0, 10.0)
    h.observe(1810.0, 50.0, 5.0)  # bucket 3; buckets 1 and 2 saw no finished job
    t, c, g = h.complete_steps(2400.0)
    assert t.tolist() == [0.0, 600.0, 1200.0, 1800.0]
    assert c.tolist() == [100.0, 0.0, 0.0, 50.0] and g.tolist() == [10.0, 0.0, 0.0, 5.0]
    assert len(h.complete_steps(2399.0)[0]) == 3  # bucket 3 is still open
    t, c, _ = h.complete_steps(2400.0, since_s=1200.0)
    assert t.tolist() == [1200.0, 1800.0] and c.tolist() == [0.0, 50.0]
    assert len(h.complete_steps(2400.0, since_s=9000.0)[0]) == 0
    assert len(DemandHistory().complete_steps(1e6)[0]) == 0


def test_only_the_last_max_steps_buckets_are_kept() -> None:
    h = DemandHistory(600.0, max_steps=80)
    for b in range(1000):
        h.observe(b * 600.0 + 1.0, 1.0, 0.0)
    t, c, _ = h.complete_steps(1000 * 600.0)
    assert 80 <= len(t) <= 80 + 80 // 8 + 1  # trimmed in batches
    assert t[-1] == 999 * 600.0 and np.all(c == 1.0)
    with pytest.raises(ValueError):
        DemandHistory(600.0, max_steps=0)


def test_history_forecaster_feeds_each_bucket_once_and_reads_only_new_ones() -> None:
    cfg = config_from_mapping({"forecaster": {"use_default_model": False}})
    h = DemandHistory(600.0)
    f = HistoryForecaster(cfg, h)
    seen: list[float] = []
    real = f.impl.observe
    f.impl.observe = lambda t, c, g, duration_s=None: (seen.append(t), real(t, c, g, duration_s))
    asked: list = []
    steps = h.complete_steps
    h.complete_steps = lambda now_s, since_s=None: (asked.append(since_s), steps(now_s, since_s))[1]
    for k in range(6):
        h.observe(k * 600.0 + 5.0, 1000.0, 100.0)
        f(k * 600.0 + 6.0, 1800.0)
    f(6 * 600.0, 1800.0)
    assert seen == [k * 600.0 for k in range(6)]
    # each read starts where the last feed ended (it re-read every bucket ever observed)
    assert asked[:3] == [None, None, 600.0] and asked[-1] == 5 * 600.0
    tokens, source = f(6 * 600.0, 1800.0)
    assert source == "persistence" and tokens == pytest.approx(3 * 1100.0)
