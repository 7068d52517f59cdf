"""The daemon core: clocks, the decision log, the control service and the job path."""
