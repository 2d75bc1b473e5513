"""The needle-tissue model (paper Section II-A): parameters, geometry, cut path, the solve, insertion, fit.

* :mod:`~mpc_needle.model.params` -- needle, tissue and discretisation parameters and their files;
* :mod:`~mpc_needle.model.robot_params` -- the robot's limits and their files;
* :mod:`~mpc_needle.model.geometry` -- poses, rotations, the tissue surface;
* :mod:`~mpc_needle.model.cut_path` -- the rest cut path;
* :mod:`~mpc_needle.model.needle_model` -- :class:`NeedleModel`: state, insertion mechanics, generated solves;
* :mod:`~mpc_needle.model.insertion` -- scripted base motions (``--steps``);
* :mod:`~mpc_needle.model.fit` -- K_T from a measured deflection curve;
* :mod:`~mpc_needle.model.tissue_stretch` -- the lateral stretch quantities;
* :mod:`~mpc_needle.model.reference_kkt` -- an independent dense solve of eq. 8 (test oracle, benchmark);
* :mod:`~mpc_needle.model.codegen` -- the symbolic energy and its generated, compiled C code.
"""
