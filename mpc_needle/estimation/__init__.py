"""Tissue-motion estimation from tracked needle points (paper Section II-B).

* :mod:`~mpc_needle.estimation.settings` -- the UKF's settings and the paper's process noise;
* :mod:`~mpc_needle.estimation.ukf` -- :class:`TissueMotionEstimator`, the UKF on the cut path's translation;
* :mod:`~mpc_needle.estimation.timeline` -- late and out-of-order frames applied in capture order;
* :mod:`~mpc_needle.estimation.model_updater` -- odometry and visual updates into the model (its one writer);
* :mod:`~mpc_needle.estimation.factory` -- the estimator's model, UKF and updater of any experiment.
"""
