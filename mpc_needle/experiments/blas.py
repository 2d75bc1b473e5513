"""One BLAS thread for the simulated experiments.

Every matrix of the closed loop is small (the UKF's innovation covariance is at most a few dozen rows, the MPC's
QP about 60 variables).  At that size a second BLAS thread costs more than it saves, and on a machine whose
cores are all busy (``compare`` runs one trial per core) the threads of each process contend for them: a 10 cm
trial with the UKF at 30 Hz took 16 s with OpenBLAS's default of one thread per core and 6.4 s with one thread
(2 cores, 2 busy).  The number of threads also decides how BLAS splits its sums, so it changes the last bits of
a result, and the closed loop turns those into different trials: with one thread everywhere a seeded run gives
the same numbers on a machine whatever its core count, in a worker or in the caller's process.

:func:`one_blas_thread` limits BLAS to one thread for the duration of a call (threadpoolctl), and puts back
what was set before.  :func:`~mpc_needle.experiments.targeting.run_targeting`,
:func:`~mpc_needle.experiments.tracking.run_tracking`, the replays of
:mod:`~mpc_needle.experiments.replay`, :func:`~mpc_needle.experiments.soak.run_soak` and ``mpc-needle bench``
run under it.
"""

from __future__ import annotations

import functools
from typing import Callable, TypeVar

from threadpoolctl import threadpool_limits

__all__ = ["one_blas_thread"]

F = TypeVar("F", bound=Callable)


def one_blas_thread(fn: F) -> F:
    """Decorate ``fn`` so that it runs with BLAS limited to one thread (the previous limits restored after)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
