"""The last line of every --json command is strict JSON."""

import json
import math

import numpy as np

from daemon.cli import print_json


def test_non_finite_numbers_are_null_so_the_line_is_strict_json(capsys):
    print_json(
        {
            "p50": math.nan,
            "nested": {"a": [1.0, math.inf, np.float64("nan")], "b": np.array([2.0, -np.inf])},
            "n": np.int64(3),
            "ok": 0.5,
        }
    )
    line = capsys.readouterr().out.strip()
    assert "NaN" not in line and "Infinity" not in line
    obj = json.loads(line)
    assert obj == {
        "p50": None,
        "nested": {"a": [1.0, None, None], "b": [2.0, None]},
        "n": 3,
        "ok": 0.5,
    }
