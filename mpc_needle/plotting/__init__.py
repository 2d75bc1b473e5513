"""Figures, and the report that collects them.  Every function takes ``ax=`` and returns its figure.

* :mod:`~mpc_needle.plotting.axes` -- the one axes helper;
* :mod:`~mpc_needle.plotting.shape` -- the needle after an insertion (Fig. 2), a K_T fit;
* :mod:`~mpc_needle.plotting.tracking` -- Figs. 3 and 4;
* :mod:`~mpc_needle.plotting.targeting` -- Fig. 5, paths, robot velocity, the animation;
* :mod:`~mpc_needle.plotting.comparison` -- Fig. 5 per configuration;
* :mod:`~mpc_needle.plotting.distributions` -- box plots of targeting errors;
* :mod:`~mpc_needle.plotting.report` -- ``mpc-needle report``: Markdown from saved results.
"""
