import json

import pytest

from daemon.core.decision_log import Decision, DecisionLog, read_decisions


def test_round_trip_and_filter(tmp_path):
    p = tmp_path / "d.jsonl"
    log = DecisionLog(p)
    log.record(Decision(1.0, "sizing", {"n_servers": 4}, {"forecast_tokens": 1e6}, 0.5, True, "ok"))
    log.record(
        Decision(
            2.0,
            "cooling",
            {"supply_c": 22.5},
            solve_ms=12.0,
            feasible=False,
            reason="solver failed: safe setpoint",
        )
    )
    log.close()
    recs = list(read_decisions(p))
    assert [r["layer"] for r in recs] == ["sizing", "cooling"]
    assert recs[1]["feasible"] is False and "safe" in recs[1]["reason"]
    assert [r["layer"] for r in read_decisions(p, "cooling")] == ["cooling"]
    assert log.counts == {"sizing": 1, "cooling": 1}
    assert log.last("sizing").output == {"n_servers": 4}


def test_numpy_values_serialise(tmp_path):
    np = pytest.importorskip("numpy")
    log = DecisionLog(tmp_path / "d.jsonl")
    log.record(Decision(0.0, "tp_window", {"counts": {8: np.int64(2)}, "u": np.float64(0.5)}))
    log.close()
    rec = next(read_decisions(tmp_path / "d.jsonl"))
    assert rec["output"] == {"counts": {"8": 2}, "u": 0.5}


def test_corrupt_line_named(tmp_path):
    p = tmp_path / "d.jsonl"
    p.write_text(json.dumps({"layer": "x"}) + "\n{not json\n")
    with pytest.raises(ValueError, match=r"d\.jsonl:2"):
        list(read_decisions(p))


def test_memory_only_tail():
    log = DecisionLog(None, keep_last=3)
    for i in range(5):
        log.record(Decision(float(i), "dvfs", {"i": i}))
    assert [d.output["i"] for d in log.tail()] == [2, 3, 4]
    assert log.counts["dvfs"] == 5


def test_a_live_log_appends_a_simulated_runs_log_starts_afresh(tmp_path):
    p = tmp_path / "d.jsonl"
    for _ in range(2):  # a daemon restarted: both runs' decisions kept
        log = DecisionLog(p)
        log.record(Decision(1.0, "sizing", {}, {}))
        log.close()
    assert len(list(read_decisions(p))) == 2
    for _ in range(2):  # a simulated run written twice into one report directory: the last only
        log = DecisionLog(p, append=False)
        log.record(Decision(1.0, "cooling", {}, {}))
        log.close()
    assert [r["layer"] for r in read_decisions(p)] == ["cooling"]


def test_a_live_log_is_on_disk_after_each_record_a_simulated_one_buffers(tmp_path):
    live = DecisionLog(tmp_path / "live.jsonl")  # read with tail -f; must survive a SIGKILL
    live.record(Decision(1.0, "override", {"supply_c": 22.0}))
    assert [r["layer"] for r in read_decisions(tmp_path / "live.jsonl")] == ["override"]
    sim = DecisionLog(tmp_path / "sim.jsonl", append=False, flush_each=False)
    sim.record(Decision(1.0, "cooling", {"supply_c": 22.0}))
    assert (tmp_path / "sim.jsonl").read_text() == ""
    sim.close()
    live.close()
    assert len(list(read_decisions(tmp_path / "sim.jsonl"))) == 1
