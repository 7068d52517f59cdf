"""Token-demand forecasting: series and gap masks, baselines, the seq2seq LSTM, its versioned
model file, and the runtime :class:`daemon.forecast.forecaster.Forecaster` with its fallback
chain (see docs/predictors.md). Submodules are imported explicitly (torch loads only with
``lstm``, ``model_file`` and ``forecaster``)."""
