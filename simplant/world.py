"""The simulated rack as one world: serving pools, GPU power, zonal thermals, the RCU, energy.

The simulated adapters (``adapters/*/sim.py``) read and write this object; the dry run advances
it every ``dt_s`` of virtual time. GPU index ``g = server * gpus_per_server + local``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from simplant.cooling_power import cooling_power_w
from simplant.gpu_power import gpu_power_w
from simplant.params import PlantParams
from simplant.serving_model import PoolBank, ServingModel
from simplant.thermal import ZonalRack


@dataclass
class WorldSample:
    """One row of the dry run's time series."""

    t_s: float
    active_servers: int
    busy_gpus: int
    utilization: float
    mean_busy_clock_mhz: float
    compute_power_w: float
    cooling_power_w: float
    fan_power_w: float
    supply_c: float
    airflow_m3s: float
    return_c: float
    inlet_c: float
    max_cold_c: float
    mean_gpu_temp_c: float
    max_gpu_temp_c: float
    running: int
    waiting: int
    tokens_per_s: float = 0.0  # tokens (context + generated) processed since the last sample
    exhaust_c: list[float] = field(default_factory=list)


@dataclass
class Violations:
    """Thermal-limit violations counted per sample: by kind, and samples with any kind."""

    gpu: int = 0
    cold: int = 0
    return_: int = 0
    samples: int = 0  # samples with at least one kind (<= the number of samples)

    @property
    def total(self) -> int:
        """Sum over kinds (a sample with two kinds counts twice); see ``samples``."""
        return self.gpu + self.cold + self.return_

    def count(self, gpu: bool, cold: bool, return_: bool) -> None:
        """Count one sample's violations (each flag: that limit exceeded in the sample)."""
        self.gpu += gpu
        self.cold += cold
        self.return_ += return_
        self.samples += gpu or cold or return_


class SimWorld:
    """State of the simulated rack; ``step`` advances it by ``dt_s``."""

    def __init__(
        self,
        params: PlantParams,
        max_pools: int,
        default_clock_mhz: int,
        initial_supply_c: float,
        initial_airflow_m3s: float,
        limits_gpu_c: float,
        limits_cold_c: float,
        limits_return_c: float,
        starting_pool_utilization: float = 0.1,
    ) -> None:
        self.params = params
        r = params.rack
        self.n_servers = r.n_servers
        self.gpus_per_server = r.gpus_per_server
        n_gpus = r.n_servers * r.gpus_per_server
        self.rack = ZonalRack(params)
        self.state = self.rack.initial_state()
        self.model = ServingModel(params.serving)
        self.bank = PoolBank(self.model, max_pools=max_pools)
        self.max_pools = max_pools
        self.server_on = np.ones(r.n_servers, dtype=bool)
        self.gpu_clock_mhz = np.full(n_gpus, float(default_clock_mhz))
        self.gpu_slot = np.full(n_gpus, -1, dtype=np.int64)
        self.slot_clock_mhz = np.full(max_pools, float(default_clock_mhz))
        self.slot_starting = np.zeros(max_pools, dtype=bool)
        # busy fraction of GPUs serving outside the bank (HTTP simulated pools), per GPU
        self.external_util = np.zeros(n_gpus)
        self.supply_c = initial_supply_c
        self.airflow_m3s = initial_airflow_m3s
        self.starting_pool_utilization = starting_pool_utilization
        self.limits = (limits_gpu_c, limits_cold_c, limits_return_c)
        self.now_s = 0.0
        # energy accumulators (J)
        self.compute_energy_j = 0.0
        self.cooling_energy_j = 0.0
        self.fan_energy_j = 0.0
        self.gpu_energy_j = np.zeros(n_gpus)
        # last-step observables
        self.gpu_power_w = np.zeros(n_gpus)
        self.slot_util = np.zeros(max_pools)
        self.gpu_util = np.zeros(n_gpus)  # per GPU: its pool's busy fraction or the external one
        self.running = 0
        self.waiting = 0
        self.slot_running = np.zeros(max_pools, dtype=np.int64)
        self.slot_waiting = np.zeros(max_pools, dtype=np.int64)
        self.zones = self.rack.zones(self.state, self.supply_c, self.airflow_m3s, self.server_on)
        self.compute_power_w = 0.0
        self.cooling_power_w = 0.0
        self.fan_power_w = 0.0
        self.violations = Violations()
        self._tok_acc = 0.0
        self._last_sample_s = 0.0
        self._temp_sum = 0.0
        self._temp_n = 0
        self.max_gpu_temp_c = float(self.state.gpu_c.max())

    # --- actuators (called by the simulated adapters) ---------------------------------------
    def set_gpu_clock(self, gpu_index: int, clock_mhz: float) -> None:
        self.gpu_clock_mhz[gpu_index] = clock_mhz
        slot = self.gpu_slot[gpu_index]
        if slot >= 0:
            self.slot_clock_mhz[slot] = clock_mhz

    def set_cooling(self, supply_c: float, airflow_m3s: float) -> None:
        self.supply_c = float(supply_c)
        self.airflow_m3s = float(airflow_m3s)

    def set_server_on(self, server: int, on: bool) -> None:
        self.server_on[server] = on

    def set_gpu_utilization(self, gpu_indices: tuple[int, ...], utilization: float) -> None:
        """Busy fraction of GPUs whose work is served outside the bank (HTTP simulated pools);
        the GPU power model takes the larger of it and the bank's."""
        self.external_util[list(gpu_indices)] = utilization

    def bind_pool(self, slot: int, gpu_indices: tuple[int, ...], tp: int, starting: bool) -> None:
        self.gpu_slot[list(gpu_indices)] = slot
        self.slot_starting[slot] = starting
        self.slot_clock_mhz[slot] = float(self.gpu_clock_mhz[gpu_indices[0]])
        self.bank.set_pool(slot, tp, active=not starting)

    def pool_ready(self, slot: int, tp: int) -> None:
        self.slot_starting[slot] = False
        self.bank.set_pool(slot, tp, active=True)

    def unbind_pool(self, slot: int, tp: int) -> None:
        self.gpu_slot[self.gpu_slot == slot] = -1
        self.slot_starting[slot] = False
        self.bank.set_pool(slot, tp, active=False)

    # --- dynamics --------------------------------------------------------------------------
    def step(self, dt_s: float):
        """Advance by dt_s; returns the serving step result (finished jobs etc.)."""
        res = self.bank.advance(self.now_s, dt_s, self.slot_clock_mhz)
        self.now_s += dt_s
        util = np.asarray(res.utilization, dtype=float)
        util = np.where(self.slot_starting, self.starting_pool_utilization, util)
        self.slot_util = util
        g_util = np.where(self.gpu_slot >= 0, util[np.maximum(self.gpu_slot, 0)], 0.0)
        g_util = np.maximum(g_util, self.external_util)
        self.gpu_util = g_util
        p = gpu_power_w(self.gpu_clock_mhz, g_util, self.params.gpu_power)  # clamped there
        on_gpu = np.repeat(self.server_on, self.gpus_per_server)
        p = np.where(on_gpu, p, 0.0)
        self.gpu_power_w = p
        n, g = self.n_servers, self.gpus_per_server
        self.state = self.rack.step(
            self.state, self.supply_c, self.airflow_m3s, p.reshape(n, g), self.server_on, dt_s
        )
        z = self.rack.zones(self.state, self.supply_c, self.airflow_m3s, self.server_on)
        self.zones = z
        rack = self.params.rack
        n_on = int(self.server_on.sum())
        compute = float(p.sum()) + n_on * rack.server_base_power_w
        compute += (self.n_servers - n_on) * rack.server_standby_power_w
        rho_cp = self.params.air.rho_cp_j_m3k
        q_load = max(0.0, rho_cp * self.airflow_m3s * (float(z.return_c) - self.supply_c))
        total, _src, fan = cooling_power_w(
            q_load, self.supply_c, self.airflow_m3s, self.params.cooling_power
        )
        self.compute_power_w = compute
        self.cooling_power_w = float(total)
        self.fan_power_w = float(fan)
        self.compute_energy_j += compute * dt_s
        self.cooling_energy_j += float(total) * dt_s
        self.fan_energy_j += float(fan) * dt_s
        self.gpu_energy_j += p * dt_s
        self._tok_acc += float(np.sum(res.tokens))
        self.slot_running = res.running
        self.slot_waiting = res.waiting
        self.running = int(np.sum(res.running))
        self.waiting = int(np.sum(res.waiting))
        return res

    def gpu_temps_c(self) -> np.ndarray:
        return self.state.gpu_c.reshape(-1)

    def sample(self) -> WorldSample:
        """Observe the rack now (also counts thermal-limit violations of this sample)."""
        on_gpu = np.repeat(self.server_on, self.gpus_per_server)
        temps = self.gpu_temps_c()[on_gpu]
        z = self.zones
        cold_on = np.asarray(z.cold_c)[self.server_on]
        lg, lc, lr = self.limits
        mean_t = float(temps.mean()) if temps.size else float("nan")
        max_t = float(temps.max()) if temps.size else float("nan")
        max_cold = float(cold_on.max()) if cold_on.size else float(np.max(z.cold_c))
        self.violations.count(
            bool(temps.size and max_t > lg), bool(max_cold > lc), float(z.return_c) > lr
        )
        if temps.size:
            self._temp_sum += mean_t
            self._temp_n += 1
            self.max_gpu_temp_c = max(self.max_gpu_temp_c, max_t)
        busy = (self.gpu_slot >= 0) & on_gpu
        busy_clock = float(self.gpu_clock_mhz[busy].mean()) if busy.any() else 0.0
        active = (~self.slot_starting) & (
            np.bincount(
                np.clip(self.gpu_slot[self.gpu_slot >= 0], 0, None), minlength=self.max_pools
            )
            > 0
        )
        util = float(self.slot_util[active].mean()) if active.any() else 0.0
        span = self.now_s - self._last_sample_s
        tokens_per_s = self._tok_acc / span if span > 0 else 0.0
        self._tok_acc, self._last_sample_s = 0.0, self.now_s
        return WorldSample(
            t_s=self.now_s,
            active_servers=int(self.server_on.sum()),
            busy_gpus=int(busy.sum()),
            utilization=util,
            mean_busy_clock_mhz=busy_clock,
            compute_power_w=self.compute_power_w,
            cooling_power_w=self.cooling_power_w,
            fan_power_w=self.fan_power_w,
            supply_c=self.supply_c,
            airflow_m3s=self.airflow_m3s,
            return_c=float(z.return_c),
            inlet_c=float(cold_on.mean()) if cold_on.size else float(np.mean(z.cold_c)),
            max_cold_c=max_cold,
            mean_gpu_temp_c=mean_t,
            max_gpu_temp_c=max_t,
            running=self.running,
            waiting=self.waiting,
            tokens_per_s=tokens_per_s,
            exhaust_c=[round(float(x), 3) for x in z.exhaust_c],
        )

    @property
    def mean_gpu_temp_c(self) -> float:
        return self._temp_sum / self._temp_n if self._temp_n else float("nan")
