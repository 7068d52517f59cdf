"""A simulated rack cooling unit backed by :class:`simplant.world.SimWorld`."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from adapters.cooling.base import CoolingReading, CoolingUnit, CoolingUnitRejected

if TYPE_CHECKING:
    from simplant.world import SimWorld


class SimCoolingUnit(CoolingUnit):
    def __init__(
        self,
        world: SimWorld,
        supply_range_c: tuple[float, float],
        airflow_range_m3s: tuple[float, float],
    ) -> None:
        self._world = world
        self._supply_range = supply_range_c
        self._airflow_range = airflow_range_m3s
        self.writes = 0
        self.heartbeats = 0

    def read(self) -> CoolingReading:
        w = self._world
        return CoolingReading(
            supply_c=w.supply_c,
            return_c=float(w.zones.return_c),
            airflow_m3s=w.airflow_m3s,
            supply_setpoint_c=w.supply_c,
            airflow_setpoint_m3s=w.airflow_m3s,
            power_w=w.cooling_power_w,
        )

    def cold_zone_c(self) -> np.ndarray:
        """Per-server cold-aisle (inlet) temperatures, as rack inlet sensors would report."""
        return np.asarray(self._world.zones.cold_c)

    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        lo, hi = self._supply_range
        flo, fhi = self._airflow_range
        if not (lo - 1e-9 <= supply_c <= hi + 1e-9) or not (
            flo - 1e-9 <= airflow_m3s <= fhi + 1e-9
        ):
            raise CoolingUnitRejected(
                f"setpoint supply {supply_c:.2f} C / airflow {airflow_m3s:.3f} m3/s outside "
                f"[{lo}, {hi}] C / [{flo}, {fhi}] m3/s"
            )
        w = self._world
        if (supply_c, airflow_m3s) == (w.supply_c, w.airflow_m3s):
            return
        self.writes += 1
        w.set_cooling(supply_c, airflow_m3s)

    def heartbeat(self) -> None:
        self.heartbeats += 1

    def close(self) -> None:
        pass
