"""The daemon's forecast callable over the observed demand history.

Feeds each completed bucket of the :class:`~daemon.core.demand.DemandHistory` to the configured
forecaster (``daemon.forecast.forecaster.Forecaster``: the LSTM with its documented fallback
chain ridge -> persistence -> prior) and asks it for the tokens of the next ``horizon_s``
(30 min for sizing, 5 min for the TP window).
"""

from __future__ import annotations

from daemon.config import CoolserveConfig
from daemon.core.demand import DemandHistory
from daemon.forecast.forecaster import Forecaster


class HistoryForecaster:
    """``forecast(now_s, horizon_s) -> (tokens, source)`` from a :class:`DemandHistory`."""

    def __init__(self, cfg: CoolserveConfig, history: DemandHistory) -> None:
        self.history = history
        self.impl = Forecaster.from_config(cfg.forecaster)
        self._fed_until_s = -float("inf")
        self.source = "none"
        self.reason = ""

    def _feed(self, now_s: float) -> None:
        since = self._fed_until_s if self._fed_until_s > -float("inf") else None
        t, c, g = self.history.complete_steps(now_s, since)
        step = self.history.step_s
        for ti, ci, gi in zip(t, c, g, strict=True):
            if ti >= self._fed_until_s:
                self.impl.observe(float(ti), float(ci), float(gi), duration_s=step)
                self._fed_until_s = float(ti) + step

    def status(self, now_s: float) -> dict[str, object]:
        """Which forecaster is active now and why (the model file's note included)."""
        self._feed(now_s)
        return self.impl.status(now_s)

    def __call__(self, now_s: float, horizon_s: float) -> tuple[float, str]:
        self._feed(now_s)
        f = self.impl.forecast_tokens(horizon_s, now_s=now_s)
        self.source, self.reason = f.source, f.reason
        return float(f.total_tokens), f.source
