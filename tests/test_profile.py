"""Profile file format: round trip, shipped profile, validation errors naming the field."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from daemon.job_classes import CLASSES, JobClass
from daemon.profile import (
    DEFAULT_PROFILE_PATH,
    ProfileError,
    load_default_profile,
    load_profile,
    profile_from_dict,
)


@pytest.fixture(scope="module")
def doc() -> dict:
    return json.loads(DEFAULT_PROFILE_PATH.read_text())


def test_default_profile_loads_with_every_table():
    p = load_default_profile()
    assert p.tps == (2, 4, 8)
    assert p.clocks_mhz == (1000, 1200, 1400, 1600, 1800)
    for tp in p.tps:
        for c in CLASSES:
            t = p.dvfs_table(tp, c)
            assert t.latency_s.shape == t.power_w.shape == t.temp_c.shape == (5,)
        pool = p.pool(tp)
        assert pool.tp == tp
        assert pool.idle_power_w <= pool.busy_power_w
    assert set(p.latency_bound_s) == set(CLASSES)


def test_tp2_rows_are_table_ii(doc):
    p = load_default_profile()
    # Paper Table II, 3047 tokens -> L, 2373 -> M, 935 -> S (TP2).
    np.testing.assert_allclose(
        p.dvfs_table(2, JobClass.L).latency_s, [4.169, 3.811, 3.780, 3.732, 3.712]
    )
    np.testing.assert_allclose(
        p.dvfs_table(2, JobClass.M).power_w, [68.90, 152.78, 187.50, 193.97, 194.85]
    )
    np.testing.assert_allclose(p.dvfs_table(2, JobClass.S).temp_c, [40, 40, 43, 43, 43])


def test_round_trip(tmp_path, doc):
    p = profile_from_dict(doc)
    path = tmp_path / "p.json"
    path.write_text(p.to_json())
    q = load_profile(path)
    assert q.to_dict() == p.to_dict()
    assert q.pool(8) == p.pool(8)
    np.testing.assert_array_equal(q.dvfs_table(4, JobClass.M).power_w, p.dvfs_table(4, 1).power_w)


def test_arrays_are_read_only():
    t = load_default_profile().dvfs_table(2, JobClass.S)
    with pytest.raises(ValueError):
        t.latency_s[0] = 0.0


def test_missing_table_lookup_names_tp():
    p = load_default_profile()
    with pytest.raises(KeyError, match="TP16"):
        p.pool(16)
    with pytest.raises(KeyError, match="TP3"):
        p.dvfs_table(3, JobClass.S)


def _mutate(doc: dict, fn) -> dict:
    d = copy.deepcopy(doc)
    fn(d)
    return d


@pytest.mark.parametrize(
    ("mutation", "message"),
    [
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d.update(version=2), "version"),
        (lambda d: d.pop("pools"), r"missing field\(s\) \['pools'\]"),
        (lambda d: d.update(colour="blue"), "unknown top-level"),
        (lambda d: d.update(clocks_mhz=[1000, 1000, 1400, 1600, 1800]), "ascending"),
        (lambda d: d.update(clocks_mhz=[1000.5, 1200, 1400, 1600, 1800]), r"clocks_mhz\[0\]"),
        (lambda d: d["latency_bound_s"].pop("M"), r"latency_bound_s\.M: missing"),
        (lambda d: d["latency_bound_s"].update(M=-1), r"latency_bound_s\.M"),
        (lambda d: d["latency_bound_s"].update(X=1.0), "unknown job class"),
        (lambda d: d["dvfs"]["4"]["L"]["power_w"].pop(), r"dvfs\.4\.L\.power_w: has 4 values"),
        (lambda d: d["dvfs"]["4"]["L"].update(power_w="hot"), r"dvfs\.4\.L\.power_w"),
        (lambda d: d["dvfs"]["2"]["S"]["temp_c"].__setitem__(1, None), r"temp_c\[1\]"),
        (lambda d: d["dvfs"]["2"].pop("S"), r"dvfs\.2\.S: missing"),
        (lambda d: d["dvfs"].update(two=d["dvfs"]["2"]), "not an integer"),
        (lambda d: d["pools"]["8"].pop("busy_power_w"), r"pools\.8\.busy_power_w: missing"),
        (lambda d: d["pools"]["8"].update(capacity_tokens_per_s=0), "capacity_tokens_per_s"),
        (lambda d: d["pools"]["8"].update(idle_power_w=1e4), "idle_power_w"),
        (lambda d: d["pools"].pop("8"), "same TP degrees"),
        (lambda d: d["pools"]["2"].update(speed=1), "unknown field"),
    ],
)
def test_validation_errors_name_the_field(doc, mutation, message):
    with pytest.raises(ProfileError, match=message):
        profile_from_dict(_mutate(doc, mutation))


def test_load_profile_file_errors(tmp_path):
    with pytest.raises(ProfileError, match="cannot read profile"):
        load_profile(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ProfileError, match="not valid JSON"):
        load_profile(bad)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"format": "coolserve-profile"}))
    with pytest.raises(ProfileError, match=r"wrong\.json: missing field"):
        load_profile(wrong)


# -- the shipped profile is the build script's output, and has the paper's shape -----------------
def test_shipped_profile_is_the_build_output():
    from daemon.profiles.build_v100 import build_profile, render

    assert DEFAULT_PROFILE_PATH.read_text() == render(build_profile()), (
        "the shipped profile is stale (model defaults changed); rebuild it with "
        "python -m daemon.profiles.build_v100"
    )


def test_shipped_profile_follows_table_i_shape():
    p = load_default_profile()
    for c in CLASSES:
        lat = {tp: p.dvfs_table(tp, c).latency_s for tp in p.tps}
        assert np.all(lat[2] > lat[4]) and np.all(lat[4] > lat[8])  # TP2 > TP4 > TP8
        # Table I: per-GPU power nearly independent of TP (pool power TP8 ~ 4 x TP2).
        np.testing.assert_allclose(
            p.dvfs_table(8, c).power_w, p.dvfs_table(2, c).power_w, rtol=0.05
        )
    assert p.pool(8).busy_power_w == pytest.approx(4 * p.pool(2).busy_power_w, rel=0.02)
    # Capacity per GPU grows with TP (KV-cache headroom); TP8 is the sizing reference.
    per_gpu = [p.pool(tp).capacity_tokens_per_s / tp for tp in p.tps]
    assert per_gpu[0] < per_gpu[1] <= per_gpu[2]


def test_latency_bounds_admit_low_clocks():
    # Every profiled row meets its class bound, so DVFS may choose the lowest clock.
    p = load_default_profile()
    for tp in p.tps:
        for c in CLASSES:
            assert p.dvfs_table(tp, c).latency_s.max() <= p.latency_bound_s[c]


def test_the_live_runtime_reads_the_configured_profile_and_refuses_a_bad_one(tmp_path):
    """dvfs.profile_path was read by simulate only; coolserve run loaded the shipped one."""
    import asyncio
    import json

    from daemon.compose import compose
    from daemon.config import ConfigError, config_from_mapping
    from daemon.profile import DEFAULT_PROFILE_PATH, profile_for_config
    from tests.runtimes import dry_runtime

    data = json.loads(DEFAULT_PROFILE_PATH.read_text())
    data["name"] = "site-profile"
    p = tmp_path / "site.json"
    p.write_text(json.dumps(data))
    cfg = config_from_mapping(
        {"plant": {"rack": {"n_servers": 2}}, "dvfs": {"profile_path": str(p)}}
    )
    comp = compose(cfg, dry_run=True)
    try:
        assert dry_runtime(comp).profile.name == "site-profile"
    finally:
        asyncio.run(comp.aclose())
    bad = config_from_mapping({"dvfs": {"profile_path": str(tmp_path / "missing.json")}})
    with pytest.raises(ConfigError, match=r"dvfs.profile_path: cannot read profile .*missing.json"):
        profile_for_config(bad)


def test_a_tp_mode_the_profile_lacks_is_refused_naming_tp_modes(tmp_path):
    """tp.modes [1, 2] passed validation and crashed the MILP policies with a KeyError."""
    import subprocess
    import sys

    from daemon.config import ConfigError, config_from_mapping
    from daemon.profile import profile_for_config

    with pytest.raises(ConfigError, match=r"tp.modes \[1, 2\]: the profile .* no pool for TP 1"):
        profile_for_config(config_from_mapping({"tp": {"modes": [1, 2]}}))
    assert profile_for_config(config_from_mapping({"tp": {"modes": [2, 4]}})).tps
    cfg = tmp_path / "c.yaml"
    cfg.write_text("tp:\n  modes: [1, 2]\n")
    p = subprocess.run(
        [sys.executable, "-m", "daemon", "--config", str(cfg), "config", "check"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "no pool for TP 1" in p.stderr and "Traceback" not in p.stderr
