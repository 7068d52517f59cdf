"""Which cooling setpoint is written (controllers/cooling_precedence.py)."""

from __future__ import annotations

from daemon.config import LimitsConfig
from daemon.controllers.cooling_precedence import setpoint_to_write

LIM = LimitsConfig(supply_min_c=18.0, supply_max_c=27.0, airflow_min_m3s=0.9, airflow_max_m3s=3.0)


def test_the_controllers_proposal_within_the_limits_is_written_as_is() -> None:
    assert setpoint_to_write(24.5, 1.7, LIM, safe_mode=False) == (24.5, 1.7)


def test_proposals_and_overrides_are_clipped_to_the_limits() -> None:
    assert setpoint_to_write(30.0, 0.1, LIM, safe_mode=False) == (27.0, 0.9)
    assert setpoint_to_write(
        24.0, 1.7, LIM, safe_mode=False, override_supply_c=10.0, override_airflow_m3s=9.0
    ) == (18.0, 3.0)


def test_each_override_replaces_only_its_own_value() -> None:
    assert setpoint_to_write(24.0, 1.7, LIM, safe_mode=False, override_supply_c=21.0) == (
        21.0,
        1.7,
    )
    assert setpoint_to_write(24.0, 1.7, LIM, safe_mode=False, override_airflow_m3s=2.5) == (
        24.0,
        2.5,
    )


def test_safe_mode_outranks_the_controller_and_every_override() -> None:
    safe = (LIM.supply_min_c, LIM.airflow_max_m3s)
    assert setpoint_to_write(26.0, 1.0, LIM, safe_mode=True) == safe
    assert (
        setpoint_to_write(
            26.0, 1.0, LIM, safe_mode=True, override_supply_c=26.5, override_airflow_m3s=1.0
        )
        == safe
    )
