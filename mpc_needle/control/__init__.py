"""Steering the needle base toward a target.

* :mod:`~mpc_needle.control.protocol` -- the :class:`Controller` protocol and its step record;
* :mod:`~mpc_needle.control.reactive` -- the paper's reactive law (eq. 14);
* :mod:`~mpc_needle.control.predictive` -- the model-predictive controller (OSQP);
* :mod:`~mpc_needle.control.safety_guard` -- the tissue-stretch safety filter on every command;
* :mod:`~mpc_needle.control.tip_bias` -- the visual tip correction of the aim (paper eq. 14: the tip velocity
  from the measured tip).
"""
