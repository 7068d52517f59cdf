"""One server's capacity (sizing's C_8) and the synthetic day's scale follow the rack's GPUs."""

from __future__ import annotations

import pytest

from daemon.config import ConfigError, config_from_mapping
from daemon.controllers.sizing import server_capacity_tokens_per_s
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload

CAPS = {2: 3346.0, 4: 8105.9, 8: 16241.0}  # the shipped V100 profile, tokens/s per pool


def test_server_capacity_is_tp8_else_the_best_whole_server_mix_allowed() -> None:
    assert server_capacity_tokens_per_s(CAPS, (2, 4, 8), 8) == 16241.0  # the default rack
    assert server_capacity_tokens_per_s(CAPS, (2, 4, 8), 16) == 2 * 16241.0
    assert server_capacity_tokens_per_s(CAPS, (2, 4), 4) == 8105.9  # TP8 cannot fit 4 GPUs
    assert server_capacity_tokens_per_s(CAPS, (2,), 8) == 4 * 3346.0  # TP8 not allowed
    assert server_capacity_tokens_per_s(CAPS, (2,), 2) == 3346.0
    with pytest.raises(ConfigError, match=r"tp\.modes \[1\]"):
        server_capacity_tokens_per_s(CAPS, (1,), 8)


def _peak(rack: dict, modes: list[int]) -> float:
    cfg = config_from_mapping({"plant": {"rack": rack}, "tp": {"modes": modes}})
    src = default_workload(cfg, load_default_profile(), 0.02, 0, peak_frac=0.5).description
    return float(src.split("peak_total_tokens_per_s=")[1].split(",")[0])


def test_synthetic_day_is_a_share_of_the_racks_own_capacity() -> None:
    """Before, 4- and 2-GPU servers got the load of 8-GPU TP8 servers (120 % / 240 % of them)."""
    assert _peak({}, [2, 4, 8]) == pytest.approx(0.5 * 10 * 16241.0)
    assert _peak({"gpus_per_server": 4}, [4]) == pytest.approx(0.5 * 10 * 8105.9)
    assert _peak({"gpus_per_server": 2}, [2]) == pytest.approx(0.5 * 10 * 3346.0)
    assert _peak({"n_servers": 5}, [2, 4, 8]) == pytest.approx(0.5 * 5 * 16241.0)
