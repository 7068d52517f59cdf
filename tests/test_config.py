import pytest

from daemon.config import ConfigError, config_from_mapping, load_config


def test_defaults_are_valid():
    cfg = load_config(environ={})
    assert cfg.plant.rack.n_servers == 10
    assert cfg.limits.supply_min_c == 18.0


def test_out_of_range_names_field_and_range():
    with pytest.raises(ConfigError) as e:
        config_from_mapping({"plant": {"rack": {"n_servers": 0}}})
    msg = str(e.value)
    assert "plant.rack.n_servers" in msg
    assert "ge 1" in msg


def test_unknown_field_rejected():
    with pytest.raises(ConfigError, match="limits.bogus"):
        config_from_mapping({"limits": {"bogus": 1}})


def test_cross_field_checks():
    with pytest.raises(ConfigError, match="supply_min_c"):
        config_from_mapping({"limits": {"supply_min_c": 26, "supply_max_c": 20}})
    with pytest.raises(ConfigError, match="tp.modes"):
        config_from_mapping({"tp": {"modes": [3]}})


@pytest.mark.parametrize(
    "mapping, message",
    [
        ({"plant": {"cooling_power": {"cop_a0": -100}}}, r"COP -97.8 <= 0 at 18 C, within limits"),
        # a parabola positive at both supply limits (1.5 at 18 and 27 C) but not between them
        (
            {"plant": {"cooling_power": {"cop_a2": 0.1, "cop_a1": -4.5, "cop_a0": 50.125}}},
            r"COP -0.5 <= 0 at 22.5 C",
        ),
        ({"plant": {"serving": {"weight_bytes": 1e15}}}, r"does not fit the GPUs of TP2, TP4, TP8"),
        (
            {"plant": {"gpu_power": {"min_power_w": 150, "max_power_w": 100}}},
            r"min_power_w must be <= plant.gpu_power.max_power_w",
        ),
        ({"classes": {"s_context_tokens": 5000}}, r"s_context_tokens must be <= m_context_tokens"),
        ({"classes": {"s_generated_tokens": 400}}, r"s_generated_tokens must be <= m_generated"),
        ({"limits": {"cold_max_c": 15}}, r"cold_max_c must be above supply_min_c"),
    ],
)
def test_plant_and_class_settings_no_simulation_could_run_are_refused(mapping, message):
    with pytest.raises(ConfigError, match=message):
        config_from_mapping(mapping)


def test_yaml_file_and_env_override(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("plant:\n  rack:\n    n_servers: 6\nmpc:\n  horizon_steps: 3\n")
    cfg = load_config(f, environ={"COOLSERVE__MPC__HORIZON_STEPS": "4"})
    assert cfg.plant.rack.n_servers == 6
    assert cfg.mpc.horizon_steps == 4


def test_bad_yaml_and_missing_file(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("plant: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(f, environ={})
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.yaml", environ={})
    f.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(f, environ={})


def test_bad_env_value():
    with pytest.raises(ConfigError, match="plant.rack.n_servers"):
        load_config(environ={"COOLSERVE__PLANT__RACK__N_SERVERS": "many"})


def test_cli_config_check_reports_error(tmp_path, capsys):
    from daemon.cli import main

    f = tmp_path / "c.yaml"
    f.write_text("limits:\n  gpu_max_c: 200\n")
    assert main(["--config", str(f), "config", "check"]) == 2
    err = capsys.readouterr().err
    assert "limits.gpu_max_c" in err and "le 95" in err


def test_a_config_file_that_is_not_utf8_names_its_line(tmp_path):
    f = tmp_path / "latin1.yaml"
    f.write_bytes(b"limits:\n  supply_min_c: \xff\n")
    with pytest.raises(ConfigError, match=r"latin1.yaml: line 2: not UTF-8 text \(byte 0xff\)"):
        load_config(f, environ={})


@pytest.mark.parametrize(
    ("env", "why"),
    [
        ({"COOLSERVE__PLANT__GPU_POWER__A0_W": ".nan"}, "a0_w: Input should be a finite number"),
        ({"COOLSERVE__PLANT__COOLING_POWER__COP_A0": ".inf"}, "cop_a0: Input should be a finite"),
        ({"COOLSERVE__LIMITS__SUPPLY_MIN_C": ".inf"}, "supply_min_c: Input should be a finite"),
        ({"COOLSERVE__TP__MODES": "[]"}, "tp.modes: Tuple should have at least 1 item"),
        ({"COOLSERVE__TP__MODES": "[8, 8]"}, r"tp.modes lists a TP degree twice: \[8, 8\]"),
        (
            {
                "COOLSERVE__PLANT__COOLING_POWER__FAN_MODEL": "quadratic",
                "COOLSERVE__PLANT__COOLING_POWER__FAN_QUAD_D0_W": "-1",
            },
            r"fan power -439 W < 0 at 0.918 m3/s",
        ),
    ],
)
def test_values_that_would_break_the_first_step_are_refused(env, why):
    """NaN and inf in unbounded fields, no TP degree, a degree twice, a negative fan fit."""
    with pytest.raises(ConfigError, match=why):
        load_config(None, environ=env)


def test_the_papers_quadratic_fan_fit_is_accepted():
    env = {"COOLSERVE__PLANT__COOLING_POWER__FAN_MODEL": "quadratic"}
    assert load_config(None, environ=env).plant.cooling_power.fan_model == "quadratic"


def test_a_modbus_unit_must_accept_every_airflow_within_the_limits():
    """The safe setpoint is the most airflow: a unit whose 100 % fan is less refuses it."""
    env = {
        "COOLSERVE__COOLING_UNIT__ADAPTER": "modbus",
        "COOLSERVE__LIMITS__AIRFLOW_MAX_M3S": "4.0",
        "COOLSERVE__COOLING_UNIT__MAX_AIRFLOW_M3S": "3.0",
    }
    with pytest.raises(ConfigError, match=r"airflow_max_m3s \(4\) exceeds .*max_airflow_m3s \(3"):
        load_config(None, environ=env)
    env["COOLSERVE__LIMITS__AIRFLOW_MAX_M3S"] = "3.0"
    env["COOLSERVE__COOLING_UNIT__MIN_FAN_PCT"] = "40"
    with pytest.raises(ConfigError, match=r"airflow_min_m3s \(0.9\) is 30.0 % fan, below"):
        load_config(None, environ=env)
    env["COOLSERVE__COOLING_UNIT__MIN_FAN_PCT"] = "30"
    assert load_config(None, environ=env).cooling_unit.min_fan_pct == 30


def test_yaml_errors_are_one_line_and_a_key_given_twice_is_refused(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("limits:\n  supply_min_c: [1\n")
    with pytest.raises(ConfigError) as e:
        load_config(f, environ={})
    assert "\n" not in str(e.value) and "not valid YAML: line " in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_config(None, environ={"COOLSERVE__LIMITS__SUPPLY_MIN_C": "[1"})
    assert "\n" not in str(e.value) and "cannot parse value '[1'" in str(e.value)
    f.write_text(
        "limits:\n  supply_min_c: 18\nmpc:\n  horizon_steps: 3\nlimits:\n  gpu_max_c: 80\n"
    )
    with pytest.raises(
        ConfigError, match=r"line 5, column 1: key 'limits' given twice \(first at line 1\)"
    ):
        load_config(f, environ={})


def test_yaml_merge_keys_and_unhashable_keys_still_load_or_fail_cleanly(tmp_path):
    import yaml

    from daemon.config import _UniqueKeyLoader

    text = "base: &b {supply_min_c: 18.0, gpu_max_c: 80}\nlimits:\n  <<: *b\n  gpu_max_c: 81\n"
    data = yaml.load(text, Loader=_UniqueKeyLoader)  # a merged key may be overridden
    assert data["limits"] == {"supply_min_c": 18.0, "gpu_max_c": 81}
    f = tmp_path / "k.yaml"
    f.write_text("? [1, 2]\n: a\n")
    with pytest.raises(ConfigError, match="unhashable key"):
        load_config(f, environ={})


def test_supply_limits_must_lie_on_a_modbus_units_setpoint_grid():
    """26.6 C on a whole-degree register: 27 C would be written (round half to even)."""
    env = {"COOLSERVE__COOLING_UNIT__ADAPTER": "modbus", "COOLSERVE__LIMITS__SUPPLY_MAX_C": "26.6"}
    with pytest.raises(ConfigError, match=r"limits.supply_max_c \(26.6 C\) lies between two steps"):
        load_config(None, environ=env)
    env["COOLSERVE__COOLING_UNIT__SUPPLY_SETPOINT__SCALE"] = "10"  # tenths: 266 is a step
    env["COOLSERVE__COOLING_UNIT__SUPPLY_SETPOINT__REGISTER_NUMBER"] = "40020"
    assert load_config(None, environ=env).limits.supply_max_c == 26.6


def test_supply_limits_on_a_fahrenheit_register_are_checked_on_its_grid():
    """27 C is 80.6 F: a whole-degree F register would get 81 F = 27.2 C, past the limit."""
    env = {
        "COOLSERVE__COOLING_UNIT__ADAPTER": "modbus",
        "COOLSERVE__COOLING_UNIT__SUPPLY_SETPOINT__REGISTER_NUMBER": "40020",
        "COOLSERVE__COOLING_UNIT__SUPPLY_SETPOINT__UNIT": "F",
        "COOLSERVE__LIMITS__SUPPLY_MIN_C": "20",  # 68 F: a step
        "COOLSERVE__LIMITS__SUPPLY_MAX_C": "27",
    }
    safe = r"supply_max_c \(27 C\).*per F\).*the step below it, 26.6667 C, is safe"
    with pytest.raises(ConfigError, match=safe):
        load_config(None, environ=env)
    env["COOLSERVE__LIMITS__SUPPLY_MAX_C"] = str((80 - 32) * 5 / 9)  # 80 F exactly
    ok = load_config(None, environ=env)
    assert ok.limits.supply_max_c == pytest.approx(26.6667, abs=1e-3)
    # 26.67 C is 80.006 F: every setpoint below it rounds to 80 F or less, so it is safe (the
    # first version refused it, and the value its own message suggested; review)
    env["COOLSERVE__LIMITS__SUPPLY_MAX_C"] = "26.67"
    assert load_config(None, environ=env).limits.supply_max_c == 26.67
    env["COOLSERVE__LIMITS__SUPPLY_MIN_C"] = "18"  # 64.4 F: setpoints near it round to 64 F
    with pytest.raises(ConfigError, match=r"supply_min_c \(18 C\).*rounded to the step below"):
        load_config(None, environ=env)
