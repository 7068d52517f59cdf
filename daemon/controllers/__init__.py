"""Pure decision layers: numbers in, a decision out (no I/O, no clocks, no globals)."""
