"""Physical parameters of the simulated rack, with units in every name.

Defaults are the self-consistent 10 x 8-GPU rack of ``docs/plant.md`` (sources there).
Every value is configurable through the ``plant`` section of the coolserve config.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AirParams(_Strict):
    density_kg_m3: float = Field(1.18, gt=0.5, le=2.0)
    heat_capacity_j_kgk: float = Field(1006.0, gt=500.0, le=2000.0)

    @property
    def rho_cp_j_m3k(self) -> float:
        """Volumetric heat capacity rho*c_p in J/(m^3 K)."""
        return self.density_kg_m3 * self.heat_capacity_j_kgk


class RackGeometry(_Strict):
    """Geometry and air paths of the zonal rack (server 0 nearest the RCU); see docs/plant.md."""

    n_servers: int = Field(10, ge=1, le=64)
    gpus_per_server: int = Field(8, ge=1, le=16)
    # Server fan flow per powered-on server (m^3/s); rule of thumb 0.07 m^3/s per kW at dT 12 K.
    server_fan_flow_m3s: float = Field(0.18, gt=0.0, le=2.0)
    # Fan flow of a powered-off (standby) server, as a fraction of the on flow (> 0: the standby
    # power must leave the server by some air path).
    standby_fan_flow_frac: float = Field(0.1, ge=0.01, le=1.0)
    # Recirculated hot->cold flow at each server, as a fraction of that server's fan flow
    # (rack total: recirculation_frac * sum of server flows).
    recirculation_frac: float = Field(0.05, ge=0.0, le=0.5)
    # Turbulent exchange (equal flow both ways, mass-neutral) between neighbouring cold zones
    # (Phi^OC mixing part) and neighbouring hot zones (Phi^OH mixing part), as a fraction of the
    # per-server RCU flow Phi_RCU / N. The net aisle through-flows follow from mass balance.
    cold_coupling_frac: float = Field(0.2, ge=0.0, le=5.0)
    hot_coupling_frac: float = Field(0.2, ge=0.0, le=5.0)
    # Share of RCU supply air entering the cold zone of server i: b_i ~ exp(-decay * i).
    supply_distance_decay: float = Field(0.15, ge=0.0, le=2.0)
    # Zone volumes only set the air residence time V / Phi (0.1-1 s); the zone air is treated
    # as quasi-steady, so they do not change the trajectories at the 1 s step.
    cold_zone_volume_m3: float = Field(0.24, gt=0.0, le=10.0)
    hot_zone_volume_m3: float = Field(0.42, gt=0.0, le=10.0)
    server_heat_capacity_j_k: float = Field(20_000.0, gt=0.0, le=1e7)
    server_base_power_w: float = Field(500.0, ge=0.0, le=5000.0)
    server_standby_power_w: float = Field(30.0, ge=0.0, le=1000.0)


class GpuPowerParams(_Strict):
    """P_GPU(f, U) = a3*f*U + a2*f + a1*U + a0 (W, f in MHz, U in [0, 1])."""

    a3_w_per_mhz: float = 0.09
    a2_w_per_mhz: float = 0.01
    a1_w: float = 30.0
    a0_w: float = 40.0
    # Power of a GPU whose server is on but that holds no pool (idle at its lowest clock).
    min_power_w: float = Field(20.0, ge=0.0, le=200.0)
    max_power_w: float = Field(300.0, gt=0.0, le=1000.0)


class GpuThermalParams(_Strict):
    """tau * dtheta/dt = -(theta - theta_cold) + R * P + offset (a settling first-order form)."""

    tau_s: float = Field(60.0, gt=0.0, le=3600.0)
    resistance_k_per_w: float = Field(0.09, gt=0.0, le=2.0)
    offset_k: float = Field(12.0, ge=-20.0, le=60.0)


class CoolingPowerParams(_Strict):
    """COP(T) = cop_a2*T^2 + cop_a1*T + cop_a0; fan power cubic (fan laws) or quadratic (paper)."""

    cop_a2: float = 0.0068
    cop_a1: float = 0.0008
    cop_a0: float = 0.458
    fan_model: Literal["cubic", "quadratic"] = "cubic"
    fan_cubic_w_per_m3s3: float = Field(88.9, ge=0.0)
    fan_quad_d0_w: float = 543.0
    fan_quad_d1_w_per_m3s: float = -955.0
    fan_quad_d2_w_per_m3s2: float = 520.0


class PlantParams(_Strict):
    air: AirParams = AirParams()
    rack: RackGeometry = RackGeometry()
    gpu_power: GpuPowerParams = GpuPowerParams()
    gpu_thermal: GpuThermalParams = GpuThermalParams()
    cooling_power: CoolingPowerParams = CoolingPowerParams()
    # Initial temperature of every zone, server and GPU when a simulation starts (deg C).
    initial_temp_c: float = Field(24.0, ge=0.0, le=60.0)

    @model_validator(mode="after")
    def _check(self) -> PlantParams:
        return self
