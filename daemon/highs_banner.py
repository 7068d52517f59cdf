"""Keep HiGHS's start-up banner off standard output.

HiGHS (the TP MILP's solver, through PuLP and highspy) prints "Running HiGHS ..." and a licence
line to file descriptor 1 the first time a solver object is made in a process, before any
option can turn its output off; under ``--json`` that text would come before the JSON object
(``coolserve simulate --json | jq`` fails on it). :func:`silence_highs_banner` makes that first
object with descriptor 1 on /dev/null, once per process: every later one prints nothing.
"""

from __future__ import annotations

import os
import sys

_done = False


def silence_highs_banner() -> None:
    """Construct HiGHS once with stdout at the descriptor level pointed at /dev/null."""
    global _done
    if _done:
        return
    _done = True
    try:
        import highspy
    except ImportError:  # HiGHS not installed: PuLP falls back to CBC, which prints nothing
        return
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no usable descriptor 1: nothing can be printed there
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            try:
                highspy.Highs()
            finally:
                os.dup2(saved, 1)
    finally:
        os.close(saved)
