"""The tuner's settings are one table (retuner.settings): validation, the node's parameters, their run-time
changes, /tuner/status and the replay's parsing all come from it."""
import math
from dataclasses import fields, replace

import pytest

from yaw_retuner.retuner import SETTINGS_TABLE, TunerSettings
from yaw_retuner.retuner.settings import LEGACY_STATUS_KEYS


def test_every_setting_has_a_text_a_type_and_a_default_inside_its_range():
    assert len(SETTINGS_TABLE) == len(fields(TunerSettings)) >= 30
    for name, (typ, default, s) in SETTINGS_TABLE.items():
        assert s.text and typ in (int, float, bool, str), name
        if typ in (int, float):
            assert s.lo <= default <= s.hi or default == s.unknown, name
        if typ is str and s.choices is not None:              # else free text: a file, a name
            assert default in s.choices
    TunerSettings()                                            # the defaults validate


@pytest.mark.parametrize("kw, match", [
    ({"hop": 3}, r"hop must be in \[10, 100000\] samples"),
    ({"hysteresis": True}, "hysteresis must be a number"),
    ({"apply_delay": 2.5}, "apply_delay must be a whole number"),
    ({"max_interval": math.nan}, "max_interval must be in"),
    ({"actuator_lag": -0.5}, r"actuator_lag must be -1 \(not told\) or in \[0, 0.1\] s"),
    ({"sensor_delay": 11}, "sensor_delay must be -1"),
    ({"apply_mode": "sometimes"}, "apply_mode must be one of live, log_only"),
    ({"probation": 2}, "probation must be true or false"),
])
def test_a_bad_value_is_refused_naming_the_setting_its_range_and_unit(kw, match):
    with pytest.raises(ValueError, match=match):
        TunerSettings(**kw)
    with pytest.raises(ValueError, match=match):
        replace(TunerSettings(), **kw)


def test_the_status_carries_every_setting_and_reads_back_bit_for_bit():
    s = TunerSettings(hop=120, apply_mode="log_only", hysteresis=0.1 / 3, refined_gains=True, sensor_delay=2,
                      actuator_lag=0.0123456789, min_steer_rms_deg=0.3)
    values = s.status_values()
    assert set(values) == set(SETTINGS_TABLE)
    assert TunerSettings.from_status(values) == s
    with pytest.raises(ValueError, match="hop: '2.5' is not a whole number"):
        TunerSettings.from_status({**values, "hop": "2.5"})
    with pytest.raises(ValueError, match="probation: 'maybe' is not a boolean"):
        TunerSettings.from_status({**values, "probation": "maybe"})


def test_an_older_sessions_status_replays_with_the_checks_it_lacked_switched_off():
    old = TunerSettings.from_status({"hop": "250", "min_steer_rms_rad": repr(math.radians(0.2)),
                                     "steer_limit_rad": repr(math.radians(8.0))})
    assert old.min_steer_rms_deg == pytest.approx(0.2, rel=1e-12) and old.steer_limit_deg == pytest.approx(8.0)
    assert set(LEGACY_STATUS_KEYS) == {"min_steer_rms_rad", "steer_limit_rad"}
    for name, (_, default, s) in SETTINGS_TABLE.items():
        if name not in ("hop", "min_steer_rms_deg", "steer_limit_deg"):
            assert getattr(old, name) == (s.off if s.off is not None else default), name
    assert old.learn_actuator is False and old.probation is False and old.consistency_limit == 0.0


def test_the_node_declares_the_table_and_validates_run_time_changes_with_it():
    """Real rclpy: every setting is a parameter with the table's range and text; a change is validated as a
    whole (the table's message on refusal) and reaches the tuner and its status."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from yaw_retuner.nodes.tuner import Tuner
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        t = Tuner(parameter_overrides=[Parameter("state_dir", value="")], context=ctx)
        try:
            for name, (typ, default, s) in SETTINGS_TABLE.items():
                d = t.describe_parameter(name)
                assert s.text in d.description and t.get_parameter(name).value == default, name
                if typ is float:
                    r = d.floating_point_range[0]
                    assert (r.from_value, r.to_value) == (min(s.lo, s.unknown if s.unknown is not None else s.lo),
                                                          s.hi), name
                elif typ is int:
                    r = d.integer_range[0]
                    assert r.to_value == s.hi, name
            res = t.set_parameters([Parameter("actuator_lag", value=-0.5)])[0]
            assert not res.successful and "actuator_lag must be -1 (not told)" in res.reason
            assert t.core.settings.actuator_lag == -1.0
            res = t.set_parameters([Parameter("hysteresis", value=0.05), Parameter("min_steer_rms_deg", value=0.4)])
            assert all(r.successful for r in res)
            assert t.core.settings.hysteresis == 0.05 and t.core.checks.min_steer_rms_rad == math.radians(0.4)
            kv = {k.key: k.value for k in t._settings_kv}
            assert kv["hysteresis"] == "0.05" and TunerSettings.from_status(kv) == t.core.settings
        finally:
            t.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_run_time_change_that_loosens_a_safety_check_is_named():
    from yaw_retuner.retuner.settings import SAFETY_SETTINGS
    s = TunerSettings()
    assert s.loosened(s) == []
    looser = TunerSettings(probation=False, consistency_limit=0.0, max_interval=0.2, oscillation_limit=0.0,
                           margin_tolerance_deg=0.0, crossover_tolerance=0.5, bound_tolerance=1.0, trust_told=True)
    lines = s.loosened(looser)
    assert len(lines) == len(SAFETY_SETTINGS) and "probation off" in lines and "consistency_limit off" in lines
    assert "max_interval 0.05 -> 0.2" in lines and "trust_told off" not in lines
    assert looser.loosened(s) == []                                   # tightening is no news
    assert TunerSettings(consistency_limit=0.0).loosened(TunerSettings(consistency_limit=2.0)) == []  # off -> on
