"""The daemon's forecast callable over the observed demand history.

Wraps the configured forecaster (``daemon.forecast``: the LSTM with its documented fallbacks)
and converts between its step and the layers' horizons (30 min for sizing, 5 min for the TP
window): the forecast rate of the next step, times the horizon.
"""

from __future__ import annotations

from daemon.config import CoolserveConfig
from daemon.core.demand import DemandHistory


class HistoryForecaster:
    """``forecast(now_s, horizon_s) -> (tokens, source)`` from a :class:`DemandHistory`."""

    def __init__(self, cfg: CoolserveConfig, history: DemandHistory) -> None:
        self.cfg = cfg
        self.history = history
        self.source = "none"
        self._impl = None
        try:
            from daemon.forecast.forecaster import Forecaster

            self._impl = Forecaster.from_config(cfg.forecaster, step_s=history.step_s)
        except (ImportError, AttributeError):
            self._impl = None

    def __call__(self, now_s: float, horizon_s: float) -> tuple[float, str]:
        t, c, g = self.history.complete_steps(now_s)
        step = self.history.step_s
        if self._impl is not None:
            f = self._impl.forecast_from_history(t, c, g, now_s, horizon_s)
            self.source = f.source
            return float(f.total_tokens), f.source
        if t.size == 0:
            self.source = "none"
            return float("inf"), "none (no history: size for everything)"
        rate = float(c[-1] + g[-1]) / step
        self.source = "persistence"
        return rate * horizon_s, "persistence"
