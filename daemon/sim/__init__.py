"""The dry run: the daemon on simulated adapters and a virtual clock, and its report."""
