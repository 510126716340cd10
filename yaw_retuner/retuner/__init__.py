"""The run-time tuner without ROS: its settings table, the sample stream, the plant families, probation and
the tuner that joins them (docs/design.md, "The software")."""
from .families import Actuator, actuator_setting
from .probation import STEADY_MU, Change, Probation
from .settings import APPLY_MODES, MIN_HOP, SETTINGS_TABLE, TunerSettings
from .tuner import PLANT_KEYS, Verdict, WindowResult, WindowTuner, judge_windows, offline_tuner, oscillation_share

__all__ = ["Actuator", "STEADY_MU", "Change", "Probation", "APPLY_MODES", "MIN_HOP", "SETTINGS_TABLE",
           "TunerSettings", "actuator_setting", "PLANT_KEYS", "Verdict", "WindowResult", "WindowTuner",
           "judge_windows", "offline_tuner", "oscillation_share"]
