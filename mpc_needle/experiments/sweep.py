"""The trial engine of sweeps and comparisons: a local process pool or a Dask cluster, one failure path.

* :func:`run_trial` runs one :class:`~mpc_needle.experiments.sweep_spec.Trial`
  and never raises: a trial that raises becomes a :class:`TrialRecord` with
  ``status = "error"`` and its error text.
* :func:`run_trials` runs trials on an engine and hands each record to a
  callback as it finishes: ``local`` (``concurrent.futures.ProcessPoolExecutor``,
  or in this process for one worker) or Dask ``distributed`` (optional extra
  ``mpc-needle[dask]``: a scheduler address, or a ``LocalCluster``).  A worker
  that dies becomes an error record of its trial.
* :func:`run_sweep` runs a sweep file's trials into ``results.csv`` (see
  :mod:`mpc_needle.experiments.sweep_results`); ``resume`` skips those already
  in the table.  ``mpc-needle compare`` runs on the same engine
  (:mod:`mpc_needle.experiments.comparison`).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ParameterError, check_range
from ..io.archive import save_arrays
from ..io.provenance import provenance, to_jsonable
from .progress import progress
from .sweep_results import METRICS, ResultsTable, finished_trials, repair_table, write_summary
from .sweep_spec import GRID_KEYS, SweepSpec, Trial

__all__ = ["TrialRecord", "SweepRun", "run_trial", "run_trials", "run_sweep", "bench_engines"]


@dataclass(frozen=True)
class TrialRecord:
    """The outcome of one trial: the one results schema of sweeps and comparisons.

    Attributes
    ----------
    trial_id : str
    keys : dict
        The trial's grid values and seed.
    status : {"ok", "error"}
    error : str
        ``"<ExceptionType>: <message>"`` of a failed trial (at most 500 characters), else "".
    summary : dict or None
        :meth:`TargetingResult.summary <mpc_needle.experiments.targeting_result.TargetingResult.summary>`
        of a finished trial.
    seconds : float or None
        Wall time of the trial, s (None if its worker died).
    series : dict of ndarray
        The time series the trial asked to keep (:attr:`Trial.keep_series`).
    """

    trial_id: str
    keys: dict
    status: str
    error: str = ""
    summary: dict | None = None
    seconds: float | None = None
    series: dict = field(default_factory=dict)

    @classmethod
    def failed(cls, trial: Trial, error: str, seconds: float | None = None) -> "TrialRecord":
        """The record of a trial that raised, or whose worker died."""
        return cls(trial.trial_id, trial.row_keys(), "error", error[:500], None, seconds)

    def row(self) -> dict:
        """The trial's row of ``results.csv`` (see :data:`~mpc_needle.experiments.sweep_results.COLUMNS`)."""
        row = {"trial_id": self.trial_id, **{k: "" for k in GRID_KEYS}, **self.keys, "status": self.status,
               "error": self.error, "seconds": "" if self.seconds is None else round(self.seconds, 3)}
        if self.summary is not None:
            for k in METRICS[:-1]:
                row[k] = self.summary[k]
            row["stiffness_n_per_m2"] = self.summary["phantom"]["stiffness_n_per_m2"]
            row["controller_ms_median"] = self.summary["controller_ms"]["median"]
        return row


@dataclass(frozen=True)
class SweepRun:
    """What :func:`run_sweep` did."""

    out_dir: Path
    total: int
    skipped: int
    ran: int
    failed: int
    seconds: float
    engine: str


def run_trial(trial: Trial, series_dir: str | None = None) -> TrialRecord:
    """Run one trial; never raises (a failure becomes a record with ``status = "error"``).

    With ``series_dir`` the run's time series are also saved as ``<series_dir>/<trial_id>.npz``.
    """
    from .targeting import run_targeting

    t0 = time.perf_counter()
    try:
        r = run_targeting(trial.settings)
        summary = r.summary()
        if series_dir:
            save_arrays(Path(series_dir) / f"{trial.trial_id}.npz", {"target_m": r.target_m, **r.series})
        kept = {k: r.series[k] for k in trial.keep_series}
    except Exception as exc:  # noqa: BLE001 - a failing trial is data, the run goes on
        return TrialRecord.failed(trial, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)
    return TrialRecord(trial.trial_id, trial.row_keys(), "ok", "", summary, time.perf_counter() - t0, kept)


def _record_or_error(future, trial: Trial) -> TrialRecord:
    """The trial's record, or an error record if its worker died (the trial itself never raises)."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001 - e.g. BrokenProcessPool, KilledWorker
        return TrialRecord.failed(trial, f"worker failed: {type(exc).__name__}: {exc}")


def run_trials(trials: Sequence[Trial], on_record: Callable[[TrialRecord], None], *, workers: int | None = None,
               scheduler: str | None = None, dask_local: int | None = None, series_dir: str | None = None,
               clock: dict | None = None) -> str:
    """Run ``trials`` on an engine, calling ``on_record`` with each record as it finishes (any order).

    Parameters
    ----------
    trials : sequence of Trial
    on_record : callable
        Called in this process with every :class:`TrialRecord`.
    workers : int, optional
        Local pool size (default: the CPU count); 1 runs in this process.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``).
    dask_local : int, optional
        Start a Dask ``LocalCluster`` with this many single-threaded workers.
    series_dir : str, optional
        Save each trial's time series there (on the workers' file system).
    clock : dict, optional
        Its ``"t0"`` is set to the ``time.perf_counter()`` at which the trials start (after a
        cluster's start-up), for throughput figures.

    Returns
    -------
    str
        The engine, e.g. ``"local (2 workers)"``.
    """
    clock = {} if clock is None else clock
    clock["t0"] = time.perf_counter()
    if scheduler and dask_local:
        raise ParameterError("scheduler", scheduler, "either a scheduler address or dask_local, not both")
    if scheduler or dask_local is not None:
        return _run_dask(trials, series_dir, on_record, scheduler, dask_local, clock)
    n = workers or os.cpu_count() or 1
    if n <= 1 or len(trials) <= 1:
        for t in trials:
            on_record(run_trial(t, series_dir))
    else:
        pool = ProcessPoolExecutor(max_workers=min(n, len(trials)))
        try:
            futures = {pool.submit(run_trial, t, series_dir): t for t in trials}
            for f in as_completed(futures):
                on_record(_record_or_error(f, futures[f]))
        finally:  # on Ctrl-C or an error, do not run the queued trials
            pool.shutdown(wait=True, cancel_futures=True)
    return f"local ({n} workers)"


def _run_dask(trials: Sequence[Trial], series_dir, on_record, scheduler: str | None, dask_local: int | None,
              clock: dict) -> str:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError:
        raise ParameterError("scheduler", "distributed not installed", "pip install 'mpc-needle[dask]'") from None
    if scheduler:
        client, cluster, engine = Client(scheduler), None, f"dask ({scheduler})"
    else:
        check_range("dask_local", dask_local, 1, 256, "sweep", integer=True)
        import dask

        # hand out one trial at a time, as the local pool does (trials last seconds; queueing on the
        # scheduler keeps the last ones from waiting behind a busy worker)
        with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
            cluster = LocalCluster(n_workers=dask_local, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
        client, engine = Client(cluster), f"dask LocalCluster ({dask_local} workers)"
    try:
        if trials:  # import the package and load the generated code on every worker first
            client.run(_warm_worker, trials[0].settings)
        clock["t0"] = time.perf_counter()  # throughput excludes the cluster's start-up
        futures = [client.submit(run_trial, t, series_dir, pure=False) for t in trials]
        by_key = {f.key: t for f, t in zip(futures, trials)}
        for f in dask_completed(futures):
            on_record(_record_or_error(f, by_key[f.key]))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return engine


def _warm_worker(settings) -> None:
    """Import the simulation code and load the generated functions of a trial's layouts, in a worker."""
    from .functions import load_experiment_functions

    load_experiment_functions(settings)


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              dask_local: int | None = None, resume: bool = False, series: bool = False,
              quiet: bool = False) -> SweepRun:
    """Run every trial of ``spec`` not yet in ``out_dir/results.csv`` and write the summary.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : path
    workers, scheduler, dask_local
        The engine (see :func:`run_trials`).
    resume : bool
        Keep ``results.csv`` and skip its trials; otherwise an existing table is an error.
    series : bool
        Also save each trial's time series as ``trials/<id>.npz`` (written by the worker: with
        ``scheduler``, on the workers' file system, so use a shared one).
    quiet : bool
        No progress bar (it is also off when stderr is not a terminal).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table_path = out / "results.csv"
    if table_path.exists() and not resume:
        raise ParameterError("out_dir", str(out), "a directory without results.csv, or resume to continue it")
    if scheduler and dask_local:
        raise ParameterError("scheduler", scheduler, "either a scheduler address or dask_local, not both")
    if workers is not None:
        check_range("workers", workers, 1, 256, "sweep", integer=True)
    trials = spec.trials()
    if resume:
        repair_table(table_path)
    done = finished_trials(table_path)
    todo = [t for t in trials if t.trial_id not in done]
    series_dir = str(out / "trials") if series else None
    meta_path = out / "sweep.json"
    runs = json.loads(meta_path.read_text()).get("runs", []) if resume and meta_path.exists() else []
    runs.append({"provenance": provenance(), "resume": resume, "trials_to_run": len(todo)})
    meta_path.write_text(json.dumps({"spec": to_jsonable(spec), "trial_ids": [t.trial_id for t in trials],
                                     "runs": runs}, indent=1, default=to_jsonable))
    table = ResultsTable(table_path)
    bar = progress(len(trials), quiet, "sweep")
    bar.update(len(trials) - len(todo))
    failed = 0
    clock: dict = {}

    def record(rec: TrialRecord) -> None:
        nonlocal failed
        table.write(rec.row())
        failed += rec.status != "ok"
        bar.update(1)
        bar.set_postfix(failed=failed)

    try:
        engine = run_trials(todo, record, workers=workers, scheduler=scheduler, dask_local=dask_local,
                            series_dir=series_dir, clock=clock)
    finally:
        table.close()
        bar.close()
    write_summary(out, spec)
    return SweepRun(out, len(trials), len(trials) - len(todo), len(todo), failed, time.perf_counter() - clock["t0"],
                    engine)


def bench_engines(spec: SweepSpec) -> dict:
    """Throughput of the engines on one spec (trials per minute), each run from scratch in a temporary directory.

    The code cache is warmed first so that no engine pays for compilation.
    """
    import tempfile

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        run_trial(spec.trials()[0])  # warm the generated-code cache
        engines = (("local_1", {"workers": 1}), ("local_2", {"workers": 2}), ("dask_local_2", {"dask_local": 2}))
        for label, kw in engines:
            run = run_sweep(spec, Path(tmp) / label, quiet=True, **kw)
            out[f"{label}_trials_per_min"] = 60.0 * run.ran / run.seconds
    out["speedup_local_2_over_1"] = out["local_2_trials_per_min"] / out["local_1_trials_per_min"]
    out["dask_over_local_2"] = out["dask_local_2_trials_per_min"] / out["local_2_trials_per_min"]
    return out
