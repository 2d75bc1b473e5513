"""Running sweeps: a local process pool or a Dask cluster, results written as trials finish.

* Each finished trial appends one row to ``results.csv`` in the output
  directory (and, with ``series=True``, its time series as
  ``trials/<id>.npz``); ``--resume`` skips trials already in the table.
* A trial that raises is recorded with its error and seed; the sweep goes on.
* The summary (``summary.csv``, ``summary.md``, ``summary.json``) is computed
  from the rows sorted by trial, so it is identical whatever the engine, the
  number of workers or the completion order.
* Engines: ``local`` (``concurrent.futures.ProcessPoolExecutor``) or Dask
  ``distributed`` (optional extra ``mpc-needle[dask]``): connect to a
  scheduler address, or start a ``LocalCluster``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ParameterError
from .progress import progress
from .provenance import provenance, to_jsonable
from .sweep_spec import GRID_KEYS, SweepSpec, Trial

#: Per-trial numbers in the results table (from ``TargetingResult.summary``).
METRICS = ("targeting_error_mm", "reached", "final_depth_error_mm", "max_tissue_stretch_mm", "base_path_length_mm",
           "limits_respected", "clipped_commands", "ruckig_errors", "duration_s", "stiffness_n_per_m2")
COLUMNS = ("trial_id", *GRID_KEYS, "seed", "status", "error", *METRICS, "controller_ms_median", "seconds")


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


def run_trial(trial: Trial, series_dir: str | None = None) -> dict:
    """Run one trial; never raises (a failure becomes a row with ``status = "error"``)."""
    from .targeting import run_targeting

    row = {"trial_id": trial.trial_id, **{k: "" for k in GRID_KEYS}, **trial.row_keys(), "status": "ok", "error": ""}
    t0 = time.perf_counter()
    try:
        r = run_targeting(trial.settings)
        s = r.summary()
        for k in METRICS[:-1]:
            row[k] = s[k]
        row["stiffness_n_per_m2"] = s["phantom"]["stiffness_n_per_m2"]
        row["controller_ms_median"] = s["controller_ms"]["median"]
        if series_dir:
            Path(series_dir).mkdir(parents=True, exist_ok=True)
            np.savez_compressed(Path(series_dir) / f"{trial.trial_id}.npz", target_m=r.target_m, **r.series)
    except Exception as exc:  # noqa: BLE001 - a failing trial is data, the sweep goes on
        row["status"] = "error"
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def _repair(path: Path) -> None:
    """Cut a results table back to its last complete row (a sweep killed mid-write leaves half a line)."""
    if not path.is_file():
        return
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    lines = text.splitlines(keepends=True)
    if lines:
        n = len(next(csv.reader([lines[0]])))
        text = "".join([lines[0]] + [ln for ln in lines[1:] if len(next(csv.reader([ln]))) == n])
    path.write_text(text)


def _finished(path: Path) -> set[str]:
    if not path.is_file():
        return set()
    with path.open(newline="") as fh:
        return {r["trial_id"] for r in csv.DictReader(fh)}


class _Table:
    """results.csv, appended one row at a time and flushed, so an interrupted sweep keeps what finished."""

    def __init__(self, path: Path) -> None:
        new = not path.is_file() or path.stat().st_size == 0
        self._fh = path.open("a", newline="")
        self._w = csv.DictWriter(self._fh, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            self._w.writeheader()
            self._fh.flush()

    def write(self, row: dict) -> None:
        self._w.writerow(row)
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              dask_local: int | None = None, resume: bool = False, series: bool = False,
              quiet: bool = False) -> SweepRun:
    """Run every trial of ``spec`` not yet in ``out_dir/results.csv`` and write the summary.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : path
    workers : int, optional
        Local pool size (default: CPU count); 1 runs in this process.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``).
    dask_local : int, optional
        Start a Dask ``LocalCluster`` with this many single-threaded workers.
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
        raise ParameterError("--out", str(out), "a directory without results.csv, or --resume to continue it")
    if scheduler and dask_local:
        raise ParameterError("--scheduler", scheduler, "either --scheduler or --dask-local, not both")
    trials = spec.trials()
    if resume:
        _repair(table_path)
    done = _finished(table_path)
    todo = [t for t in trials if t.trial_id not in done]
    series_dir = str(out / "trials") if series else None
    meta_path = out / "sweep.json"
    runs = json.loads(meta_path.read_text()).get("runs", []) if resume and meta_path.exists() else []
    runs.append({"provenance": provenance(), "resume": resume, "trials_to_run": len(todo)})
    meta_path.write_text(json.dumps({"spec": to_jsonable(spec), "trial_ids": [t.trial_id for t in trials],
                                     "runs": runs}, indent=1, default=to_jsonable))
    table = _Table(table_path)
    bar = progress(len(trials), quiet, "sweep")
    bar.update(len(trials) - len(todo))
    failed = 0
    clock = {"t0": time.perf_counter()}
    engine = "local"

    def record(row: dict) -> None:
        nonlocal failed
        table.write(row)
        failed += row["status"] != "ok"
        bar.update(1)
        bar.set_postfix(failed=failed)

    try:
        if scheduler or dask_local is not None:
            engine = _run_dask(todo, series_dir, record, scheduler, dask_local, clock)
        else:
            n = workers or os.cpu_count() or 1
            if n <= 1 or len(todo) <= 1:
                for t in todo:
                    record(run_trial(t, series_dir))
            else:
                pool = ProcessPoolExecutor(max_workers=min(n, len(todo)))
                try:
                    futures = {pool.submit(run_trial, t, series_dir): t for t in todo}
                    for f in as_completed(futures):
                        record(_result_or_error(f, futures[f]))
                finally:  # on Ctrl-C or an error, do not run the queued trials
                    pool.shutdown(wait=True, cancel_futures=True)
            engine = f"local ({n} workers)"
    finally:
        table.close()
        bar.close()
    write_summary(out, spec)
    return SweepRun(out, len(trials), len(trials) - len(todo), len(todo), failed, time.perf_counter() - clock["t0"],
                    engine)


def _result_or_error(future, trial: Trial) -> dict:
    """The trial's row, or an error row if its worker died (the trial itself never raises)."""
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001 - e.g. BrokenProcessPool, KilledWorker
        return {"trial_id": trial.trial_id, **{k: "" for k in GRID_KEYS}, **trial.row_keys(), "status": "error",
                "error": f"worker failed: {type(exc).__name__}: {exc}"[:500], "seconds": ""}


def _run_dask(todo: list[Trial], series_dir, record, scheduler: str | None, dask_local: int | None,
              clock: dict) -> str:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError:
        raise ParameterError("--scheduler/--dask-local", "distributed not installed",
                             "pip install 'mpc-needle[dask]'") from None
    if scheduler:
        client, cluster, engine = Client(scheduler), None, f"dask ({scheduler})"
    else:
        if not (isinstance(dask_local, int) and 1 <= dask_local <= 256):
            raise ParameterError("--dask-local", dask_local, "integer 1 <= N <= 256")
        import dask

        # hand out one trial at a time, as the local pool does (trials last seconds; queueing on the
        # scheduler keeps the last ones from waiting behind a busy worker)
        with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
            cluster = LocalCluster(n_workers=dask_local, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
        client, engine = Client(cluster), f"dask LocalCluster ({dask_local} workers)"
    try:
        if todo:  # import the package and load the generated code on every worker first
            client.run(_warm_worker, todo[0].settings)
        clock["t0"] = time.perf_counter()  # throughput excludes the cluster's start-up
        futures = [client.submit(run_trial, t, series_dir, pure=False) for t in todo]
        by_key = {f.key: t for f, t in zip(futures, todo)}
        for f in dask_completed(futures):
            record(_result_or_error(f, by_key[f.key]))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return engine


def _typed_grid(r: dict) -> None:
    if r.get("rate_hz") not in ("", None):
        r["rate_hz"] = float(r["rate_hz"])
    if r.get("ukf") not in ("", None):
        r["ukf"] = r["ukf"] == "True"
    k = r.get("phantom_stiffness_n_per_m2")
    if k not in ("", None, "drawn"):
        r["phantom_stiffness_n_per_m2"] = float(k)


def _warm_worker(settings) -> None:
    """Import the simulation code and load the generated functions of a trial's layouts, in a worker."""
    from .tracking import TrackingSettings, load_experiment_functions

    load_experiment_functions(TrackingSettings(discretisation=settings.discretisation, phantom=settings.phantom))


def read_results(out_dir: str | Path, spec: SweepSpec | None = None) -> list[dict]:
    """Rows of ``results.csv``, typed, the last one per trial.  With a spec: in its trial order, rows of
    other trials dropped; without: sorted by grid values and seed."""
    by_id: dict = {}
    with (Path(out_dir) / "results.csv").open(newline="") as fh:
        for r in csv.DictReader(fh):
            _typed_grid(r)
            for k in ("seed", "clipped_commands", "ruckig_errors"):
                r[k] = int(r[k]) if r[k] not in ("", None) else None
            for k in ("targeting_error_mm", "final_depth_error_mm", "max_tissue_stretch_mm", "base_path_length_mm",
                      "duration_s", "stiffness_n_per_m2", "controller_ms_median", "seconds"):
                r[k] = float(r[k]) if r[k] not in ("", None) else None
            for k in ("reached", "limits_respected"):
                r[k] = r[k] == "True" if r[k] not in ("", None) else None
            by_id[r["trial_id"]] = r
    if spec is not None:
        return [by_id[t.trial_id] for t in spec.trials() if t.trial_id in by_id]
    return sorted(by_id.values(), key=lambda r: (tuple((type(r[k]).__name__, r[k]) for k in GRID_KEYS), r["seed"]))


def summarise_rows(rows: list[dict]) -> list[dict]:
    """Per grid point: targeting error mean, std, median, max; success rate; stretch; failures."""
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple((k, r[k]) for k in GRID_KEYS if r[k] not in ("", None)), []).append(r)
    out = []
    for key, g in groups.items():
        ok = [r for r in g if r["status"] == "ok"]
        err = np.array([r["targeting_error_mm"] for r in ok])
        st = np.array([r["max_tissue_stretch_mm"] for r in ok])
        out.append({**dict(key), "trials": len(g), "failed": len(g) - len(ok),
                    "error_mean_mm": _f(err.mean()) if len(ok) else None,
                    "error_std_mm": _f(err.std()) if len(ok) else None,
                    "error_median_mm": _f(np.median(err)) if len(ok) else None,
                    "error_max_mm": _f(err.max()) if len(ok) else None,
                    "success_rate": _f(np.mean([r["status"] == "ok" and bool(r["reached"]) for r in g])),  # failed = miss
                    "stretch_max_mm": _f(st.max()) if len(ok) else None,
                    "limits_respected": all(r["limits_respected"] for r in ok) if ok else None})
    return out


def _f(x) -> float:
    return float(x) if math.isfinite(float(x)) else None


def write_summary(out_dir: str | Path, spec: SweepSpec | None = None) -> list[Path]:
    """Write ``summary.json``, ``summary.csv`` and ``summary.md`` from ``results.csv``."""
    out = Path(out_dir)
    summary = summarise_rows(read_results(out, spec))
    paths = [out / "summary.json", out / "summary.csv", out / "summary.md"]
    paths[0].write_text(json.dumps(summary, indent=1, allow_nan=False))
    if summary:
        with paths[1].open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(summary[0]))
            w.writeheader()
            w.writerows(summary)
    paths[2].write_text(format_summary(summary) + "\n")
    return paths


def format_summary(summary: list[dict]) -> str:
    """Markdown table of a sweep summary."""
    if not summary:
        return "(no trials)"
    keys = [k for k in GRID_KEYS if k in summary[0]]
    head = "| " + " | ".join(keys) + " | trials | failed | error mean ± std (mm) | median | max | success | " \
        "max stretch (mm) | limits |"
    lines = [head, "|" + "---|" * (len(keys) + 8)]
    for s in summary:
        def num(x, fmt="{:.2f}"):
            return "n/a" if x is None else fmt.format(x)
        lines.append("| " + " | ".join(str(s[k]) for k in keys) +
                     f" | {s['trials']} | {s['failed']} | {num(s['error_mean_mm'])} ± {num(s['error_std_mm'])} | "
                     f"{num(s['error_median_mm'])} | {num(s['error_max_mm'])} | "
                     f"{num(s['success_rate'] and 100 * s['success_rate'], '{:.0f} %')} | "
                     f"{num(s['stretch_max_mm'])} | "
                     f"{'n/a' if s['limits_respected'] is None else 'ok' if s['limits_respected'] else 'EXCEEDED'} |")
    return "\n".join(lines)


def bench_engines(spec: SweepSpec) -> dict:
    """Throughput of the engines on one spec (trials per minute), each run from scratch in a temporary directory.

    The code cache is warmed first so that no engine pays for compilation.
    """
    import tempfile

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        run_trial(spec.trials()[0])  # warm the generated-code cache
        for label, kw in (("local_1", {"workers": 1}), ("local_2", {"workers": 2}), ("dask_local_2", {"dask_local": 2})):
            run = run_sweep(spec, Path(tmp) / label, quiet=True, **kw)
            out[f"{label}_trials_per_min"] = 60.0 * run.ran / run.seconds
    out["speedup_local_2_over_1"] = out["local_2_trials_per_min"] / out["local_1_trials_per_min"]
    out["dask_over_local_2"] = out["dask_local_2_trials_per_min"] / out["local_2_trials_per_min"]
    return out
