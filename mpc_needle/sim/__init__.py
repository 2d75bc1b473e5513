"""The simulated world: the plant the estimator and the controllers never see inside.

* :mod:`~mpc_needle.sim.random_streams` -- the named, seeded random streams;
* :mod:`~mpc_needle.sim.motion_profiles` -- tissue motion (manual, breathing, still);
* :mod:`~mpc_needle.sim.phantom` -- the phantom: a finer needle model with its own K_T and motion;
* :mod:`~mpc_needle.sim.tracker` -- two orthogonal cameras tracking needle points;
* :mod:`~mpc_needle.sim.faults` -- injected tracking faults (dropouts, outliers, latency, ...);
* :mod:`~mpc_needle.sim.frames` -- tracked frames and the frames in flight;
* :mod:`~mpc_needle.sim.camera_feed` -- cameras, faults and latency as one sensing chain;
* :mod:`~mpc_needle.sim.robot` -- the robot holding the needle (ruckig, 1 kHz);
* :mod:`~mpc_needle.sim.scripted_base` -- a base moved by a script instead of a robot.
"""
