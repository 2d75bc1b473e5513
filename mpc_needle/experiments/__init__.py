"""The experiments: the closed loop and what runs on it, with their settings and results.

* :mod:`~mpc_needle.experiments.closed_loop` -- one step per control period, robot to safety guard;
* :mod:`~mpc_needle.experiments.functions` -- the generated code of an experiment's two models;
* tracking (paper Section III-B): :mod:`~mpc_needle.experiments.tracking_settings`,
  :mod:`~mpc_needle.experiments.tracking`, :mod:`~mpc_needle.experiments.tracking_result`;
* targeting (Section III-C): :mod:`~mpc_needle.experiments.targeting_settings`,
  :mod:`~mpc_needle.experiments.targeting`, :mod:`~mpc_needle.experiments.targeting_recorder`,
  :mod:`~mpc_needle.experiments.targeting_result`, and scenario files :mod:`~mpc_needle.experiments.scenario`;
* :mod:`~mpc_needle.experiments.soak` -- an hour of tracking through dropouts;
* sweeps and the comparison: :mod:`~mpc_needle.experiments.sweep_spec`, :mod:`~mpc_needle.experiments.sweep`
  (the engine), :mod:`~mpc_needle.experiments.sweep_results`, :mod:`~mpc_needle.experiments.comparison`;
* :mod:`~mpc_needle.experiments.bench` -- medians of the hot paths;
* :mod:`~mpc_needle.experiments.progress` -- progress bars.
"""
