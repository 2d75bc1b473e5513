"""Constants shared by the experiment tests: a short targeting run, and the wall-clock columns of a sweep."""

from dataclasses import replace

from mpc_needle.experiments.targeting_settings import TargetingSettings

#: A 3 cm targeting run in still tissue, 2 mm off the axis (seed 0).
SHORT = replace(TargetingSettings(motion="still", seed=0), target_depth_m=0.03, target_lateral_m=0.002)
TIMING = ("seconds", "controller_ms_median")  # wall-clock fields, not results
