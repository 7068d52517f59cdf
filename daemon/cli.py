"""The ``coolserve`` command line: one CLI, subcommands discovered in ``daemon.commands``."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import pkgutil
import sys
from collections.abc import Callable, Sequence
from typing import Any

from daemon import commands
from daemon.config import ConfigError


class CommandError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def int_at_least(low: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``low``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {v}")
        return v

    parse.__name__ = f"int >= {low}"
    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="coolserve",
        description="Co-optimize compute and cooling for LLM inference beside vLLM.",
    )
    parser.add_argument(
        "--config", metavar="FILE", default=None, help="YAML config file (env: COOLSERVE__...)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"daemon.commands.{info.name}")
        mod.register(sub)
    return parser


def print_json(obj: Any) -> None:
    """Print one JSON object on one line (the last line of a --json command); a value that is
    not a finite number (NaN, ±inf: e.g. a latency of a class with no jobs) is ``null``, so the
    line is strict JSON."""
    text = json.dumps(_finite(obj), separators=(",", ":"), default=_json_default, allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    try:
        import numpy as np

        if isinstance(o, np.ndarray):
            return _finite(o.tolist())
        if isinstance(o, np.floating):
            return _finite(float(o))
    except ImportError:  # pragma: no cover
        pass
    return o


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        from daemon.highs_banner import silence_highs_banner

        silence_highs_banner()  # before any command prints (its banner would precede --json)
        rc = args.func(args)
    except (ConfigError, CommandError) as e:
        sys.stderr.write(f"coolserve: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("coolserve: interrupted\n")
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
