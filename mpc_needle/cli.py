"""Command-line interface of the ``mpc-needle`` command.

Commands (``mpc-needle COMMAND --help`` lists each one's options):

* ``shape``   -- predict the needle shape for a scripted base motion (paper Fig. 2, scenarios 1-3);
* ``fit-kt``  -- fit K_T to a measured (or synthetic) tip deflection curve;
* ``track``   -- the tissue-motion tracking experiment (Section III-B, Table II, Figs. 3-4);
* ``target``  -- one closed-loop targeting run (Section III-C, Fig. 5), reactive or predictive;
* ``compare`` -- the controller comparison on the same seeds (the main job);
* ``sweep``   -- a grid of seeded targeting trials from a TOML file (local pool or Dask);
* ``soak``    -- an hour of tracking in breathing tissue through periodic dropouts;
* ``report``  -- a Markdown report from saved results;
* ``codegen`` -- generate and compile the model functions into the cache;
* ``bench``   -- medians of the hot paths.

Library errors name library fields (``rate_hz``); :func:`main` reports them
under the option that set them (``--rate``) and exits with status 2.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import ParameterError
from .estimation.settings import MOTION_MODELS
from .model.insertion import SCENARIOS, parse_steps, run_steps
from .model.needle_model import NeedleModel
from .model.params import KT_MAX, Discretisation, TissueParams, available, load_needle, load_tissue
from .sim.motion_profiles import PROFILES
from .sim.tracker import TRACKER_KINDS

if TYPE_CHECKING:  # the settings classes are imported when the parser is built
    from .experiments.targeting_settings import TargetingSettings
    from .experiments.tracking_settings import TrackingSettings

DEFAULT_NEEDLE = "chiba-22g"
DEFAULT_TISSUE = "gelatin-phantom"


def _finite_float(name: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        return value
    return parse


def _plant_name(text: str) -> str:
    from .sim.plant_settings import plant_preset

    try:
        plant_preset(text)
    except ParameterError as exc:
        raise argparse.ArgumentTypeError(f"--plant must be {exc.allowed}, got {text!r}") from None
    return text


def _add_plant_arg(p: argparse.ArgumentParser, default: str | None, shown: str | None = None) -> None:
    p.add_argument("--plant", type=_plant_name, default=default, metavar="ideal|realistic|hard",
                   help="the simulated plant: ideal (the estimator's own model), realistic or hard (non-rigid "
                        "motion, viscoelastic and nonlinear layered tissue, parameter and registration errors); "
                        f'"<preset>/<effect>" for one effect alone [{shown or default}]')


def _with_plant(phantom, name: str | None):
    """``phantom`` (PhantomSettings) with the plant preset ``name`` (None: unchanged)."""
    from .sim.plant_settings import plant_preset

    return phantom if name is None else dataclasses.replace(phantom, plant=plant_preset(name))


def _add_discretisation_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--segment-length", type=_finite_float("--segment-length"), default=0.01,
                   help="needle segment length h, m [%(default)s]")
    p.add_argument("--order", type=int, default=3, help="polynomial order r of the needle segments, >= 3 [%(default)s]")
    p.add_argument("--cut-segment-length", type=_finite_float("--cut-segment-length"), default=0.001,
                   help="rest cut path segment length, m [%(default)s]")


def _discretisation(args: argparse.Namespace) -> Discretisation:
    return Discretisation(segment_length_m=args.segment_length, order=args.order,
                          cut_segment_length_m=args.cut_segment_length)


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--needle", default=DEFAULT_NEEDLE,
                   help=f"needle name ({', '.join(available('needles'))}) or TOML path [%(default)s]")
    p.add_argument("--tip", choices=("bevel", "symmetric"), help="tip model [from the needle file]")
    p.add_argument("--bevel-dir", default="+y", choices=("+x", "-x", "+y", "-y"),
                   help="side of the shaft where the sharp tip lies at the start [%(default)s]")
    p.add_argument("--tissue", default=DEFAULT_TISSUE,
                   help=f"tissue name ({', '.join(available('tissues'))}) or TOML path [%(default)s]")
    p.add_argument("--kt", type=_finite_float("--kt"),
                   help="override K_T of every tissue layer, N/m² (> 0)")
    _add_discretisation_args(p)
    p.add_argument("--backend", choices=("auto", "compiled", "vm"), default="auto",
                   help="generated C code or CasADi's VM [%(default)s]")


def _model_from_args(args: argparse.Namespace) -> NeedleModel:
    needle = load_needle(args.needle)
    if args.tip:
        needle = needle.with_tip(args.tip)
    tissue = load_tissue(args.tissue)
    if args.kt is not None:
        if not 0 < args.kt <= KT_MAX:
            raise ParameterError("--kt", args.kt, f"0 < K_T <= {KT_MAX:g} (N/m²)")
        tissue = tissue.with_stiffness(args.kt)
    disc = _discretisation(args)
    return NeedleModel(needle, tissue, disc, bevel_direction=args.bevel_dir, backend=args.backend)


def _save(fig, path: str) -> None:
    try:
        fig.savefig(path, dpi=120)
    except (OSError, ValueError) as exc:
        raise ParameterError("--plot", path, f"a writable image path (.png, .pdf, .svg): {exc}") from None


def cmd_shape(args: argparse.Namespace) -> int:
    steps = parse_steps(args.steps)
    model = _model_from_args(args)
    rec = run_steps(model, steps)
    if args.plot:
        from .plotting.shape import plot_shape

        fig = plot_shape(rec, label=model.needle.name)
        fig.suptitle(f"{model.needle.name}, {model.needle.tip} tip, K_T = "
                     f"{', '.join(f'{k:.0f}' for k in model.tissue.stiffnesses)} N/m², steps {args.steps}")
        _save(fig, args.plot)
    if args.json:
        print(json.dumps(rec.to_json()))
    else:
        tip = rec.tip_m[-1] * 1e3
        print(f"needle {model.needle.name} ({model.needle.tip} tip, bevel {args.bevel_dir}), "
              f"{model.layout.segments} segments of order {model.layout.order}, "
              f"backend {model.functions.report.backend}")
        print(f"steps: {args.steps}")
        print(f"final tip: x = {tip[0]:.3f} mm, y = {tip[1]:.3f} mm, z = {tip[2]:.3f} mm; "
              f"deflection {rec.tip_deflection_m[-1] * 1e3:.3f} mm")
        print(f"inserted length {rec.inserted_length_m * 1e3:.2f} mm, free length {rec.free_length_m * 1e3:.2f} mm")
        if args.plot:
            print(f"figure: {args.plot}")
    return 0


def cmd_codegen(args: argparse.Namespace) -> int:
    from .experiments.functions import layout_for
    from .model.codegen.build import load_functions

    needles = args.needle or available("needles")
    disc = _discretisation(args)
    rows = []
    seen = set()
    for name in needles:
        nd = load_needle(name)
        lay = layout_for(name, disc)
        if lay in seen:
            continue
        seen.add(lay)
        funs = load_functions(lay, "auto")
        rep = funs.report
        rows.append({"needle": nd.name, "layout": lay.key(), "backend": rep.backend, "built": rep.built,
                     "seconds": round(rep.seconds, 3), "library": rep.library, "reason": rep.reason})
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            what = "built" if r["built"] else ("cached" if r["backend"] == "compiled" else "VM")
            print(f"{r['needle']:<18} {r['layout']:<24} {what:<7} {r['seconds']:8.2f} s  {r['library'] or r['reason']}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .experiments.bench import format_table, run_bench

    results = run_bench(quick=args.quick)
    if args.json:
        print(json.dumps(results))
    else:
        print(format_table(results))
    return 0


def _read_csv(path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ParameterError("--data", path, f"a readable CSV file ({exc.strerror})") from None
    if not rows or not {"depth_m", "deflection_m"} <= set(rows[0]):
        raise ParameterError("--data", path, "a CSV with header columns depth_m, deflection_m")
    try:
        depth = np.array([float(r["depth_m"]) for r in rows])
        defl = np.array([float(r["deflection_m"]) for r in rows])
    except (TypeError, ValueError):
        raise ParameterError("--data", path, "numeric depth_m and deflection_m values") from None
    return depth, defl


def cmd_fit_kt(args: argparse.Namespace) -> int:
    from .model.fit import fit_kt, simulate_deflection

    needle = load_needle(args.needle)
    if args.tip:
        needle = needle.with_tip(args.tip)
    disc = _discretisation(args)
    steps = parse_steps(args.steps)
    if (args.data is None) == (args.synthetic is None):
        raise ParameterError("--data/--synthetic", None, "exactly one of --data FILE.csv or --synthetic K_T")
    truth = None
    if args.data is not None:
        depth, defl = _read_csv(args.data)
    else:
        if not args.synthetic > 0:
            raise ParameterError("--synthetic", args.synthetic, "> 0 (N/m²)")
        if not args.noise >= 0:
            raise ParameterError("--noise", args.noise, ">= 0 (m)")
        truth = args.synthetic
        d, w = simulate_deflection(needle, TissueParams.uniform(truth), steps, disc, bevel_direction=args.bevel_dir,
                                   backend=args.backend)
        keep = np.r_[True, np.diff(d) > 1e-6]
        rng = np.random.default_rng(args.seed)
        depth, defl = d[keep], w[keep] + rng.normal(0.0, args.noise, keep.sum())
    t0 = time.perf_counter()
    fit = fit_kt(depth, defl, needle, steps, disc, bevel_direction=args.bevel_dir, backend=args.backend)
    elapsed = time.perf_counter() - t0
    out = {"kt_n_per_m2": fit.kt_n_per_m2, "kt_std_n_per_m2": fit.kt_std_n_per_m2,
           "rms_residual_m": fit.rms_residual_m, "evaluations": fit.evaluations, "seconds": elapsed,
           "samples": int(len(depth))}
    if truth is not None:
        out["true_kt_n_per_m2"] = truth
        out["relative_error"] = fit.kt_n_per_m2 / truth - 1.0
    if args.plot:
        from .plotting.shape import plot_deflection_fit
        md, mw = simulate_deflection(needle, TissueParams.uniform(fit.kt_n_per_m2), steps, disc,
                                     bevel_direction=args.bevel_dir, backend=args.backend)
        _save(plot_deflection_fit(depth, defl, mw, md, kt=fit.kt_n_per_m2), args.plot)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"K_T = {fit.kt_n_per_m2:.1f} ± {fit.kt_std_n_per_m2:.1f} N/m² "
              f"(rms residual {fit.rms_residual_m * 1e3:.3f} mm, {len(depth)} samples, "
              f"{fit.evaluations} simulations, {elapsed:.1f} s)")
        if truth is not None:
            print(f"true K_T = {truth:.1f} N/m², relative error {out['relative_error'] * 100:+.2f} %")
    return 0


def _rates(text: str) -> tuple[float, ...]:
    try:
        rates = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rates: {text!r} is not a comma-separated list of rates in Hz") from None
    if not rates or not all(math.isfinite(r) and r > 0 for r in rates):
        raise argparse.ArgumentTypeError(f"--rates: {text!r}: rates must be finite and > 0 Hz")
    return rates


#: Frames between the images of ``track --animate``.
ANIMATION_EVERY = 15


def cmd_track(args: argparse.Namespace) -> int:
    from .experiments.functions import load_experiment_functions
    from .experiments.progress import progress
    from .experiments.tracking import run_tracking
    from .experiments.tracking_result import format_fault_counts, format_table, format_tracker, save_tracking, summarise
    from .experiments.tracking_settings import TrackingSettings
    from .sim.faults import faults_from_names
    from .sim.phantom import PhantomSettings

    if not 1 <= args.seeds <= 1000:
        raise ParameterError("--seeds", args.seeds, "1 <= N <= 1000")
    if args.recording or args.points or args.ultrasound:
        return _track_recording(args)
    if args.rates is None:
        defaults = TrackingSettings()
        args.rates = (defaults.ultrasound.scanner.probe.volume_rate_hz,) if args.tracker == "ultrasound" \
            else defaults.rates_hz
    if args.save_recording and (args.seeds != 1 or args.tracker not in ("images", "ultrasound")):
        raise ParameterError("--save-recording", args.save_recording, "one seed with --tracker images or ultrasound")
    if args.animate and (args.tracker not in ("images", "ultrasound") or not args.animate.lower().endswith(".gif")):
        raise ParameterError("--animate", args.animate, "a .gif file name, with --tracker images or ultrasound")
    base = TrackingSettings(seed=args.seed, rates_hz=args.rates, motion_model=args.motion_model,
                            insertion_depth_m=args.depth,
                            phantom=_with_plant(PhantomSettings(motion=args.motion), args.plant),
                            faults=faults_from_names(args.faults), tracker_kind=args.tracker)
    funs = load_experiment_functions(base)
    results = []
    with progress(args.seeds, args.quiet or args.json or args.seeds == 1, "track") as bar:
        for i in range(args.seeds):
            results.append(run_tracking(dataclasses.replace(base, seed=args.seed + i), functions=funs,
                                        save_recording=args.save_recording,
                                        keep_frames_every=ANIMATION_EVERY if args.animate and i == 0 else 0))
            bar.update(1)
    summary = summarise(results)
    if args.out:
        written = save_tracking(results, args.out)
    if args.animate and args.tracker == "ultrasound":
        from .plotting.ultrasound import animate_volumes

        animate_volumes(results[0].stereo_frames, args.animate)
    elif args.animate:
        from .plotting.images import animate_stereo_frames

        animate_stereo_frames(results[0].stereo_frames, args.animate)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
        return 0
    r0 = results[0]
    ph = summary["phantom"] if args.seeds == 1 else summary["phantom"]["per_seed"][0]
    seeds = f"seed {args.seed}" if args.seeds == 1 else f"seeds {args.seed}..{args.seed + args.seeds - 1}"
    kt = (f"phantom K_T = {ph['stiffness_n_per_m2']:.0f} N/m²" if args.seeds == 1 else
          "phantom K_T = " + ", ".join(f"{p['stiffness_n_per_m2']:.0f}" for p in summary["phantom"]["per_seed"])
          + " N/m²")
    print(f"tracking: {r0.settings.phantom.needle} inserted {args.depth * 1e3:.0f} mm at "
          f"{r0.settings.insertion_speed_m_s * 1e3:.0f} mm/s, motion {args.motion}, UKF {args.motion_model}, "
          f"{seeds}; {kt}")
    print(format_table(summary, args.rates))
    if base.faults.active:
        print(format_fault_counts(summary, args.rates, args.faults))
    for key in ("tracker", "ultrasound"):
        if key in summary:
            print(format_tracker(summary[key]))
    if args.animate:
        print(f"wrote {args.animate}")
    print(f"wall time {summary['seconds']:.1f} s")
    if args.out:
        print(f"wrote {len(written)} files to {args.out}")
    return 0


def _track_recording(args: argparse.Namespace) -> int:
    """``track --recording DIR`` / ``--points FILE.csv`` / ``--ultrasound DIR``: the update cases on recorded data."""
    from .experiments.replay import replay_points, replay_recording, replay_ultrasound
    from .experiments.tracking_result import format_table, format_tracker, summarise
    from .experiments.tracking_settings import TrackingSettings
    from .io.archive import write_json

    given = [a for a in (args.recording, args.points, args.ultrasound) if a]
    if len(given) > 1:
        raise ParameterError("--recording/--points/--ultrasound", given, "one recorded source, not several")
    if args.ultrasound:
        source = args.ultrasound
        result = replay_ultrasound(source, TrackingSettings(motion_model=args.motion_model), rates_hz=args.rates)
        args.rates = result.settings.rates_hz
    else:
        args.rates = args.rates or TrackingSettings().rates_hz
        settings = TrackingSettings(rates_hz=args.rates, motion_model=args.motion_model)
        source = args.recording or args.points
        result = replay_recording(source, settings) if args.recording else replay_points(source, settings)
    summary = summarise([result])
    if args.out:
        write_json(Path(args.out) / "track.json", {"summary": summary, "settings": result.settings.to_dict()})
    if args.json:
        print(json.dumps(summary, allow_nan=False))
        return 0
    print(f"tracking: recording {source}, {len(result.recording.times_s)} frames, "
          f"UKF {args.motion_model}; errors against the tracked tip")
    print(format_table(summary, args.rates))
    print(format_tracker(summary.get("tracker") or summary["ultrasound"]))
    return 0


def _compare_base(args: argparse.Namespace):
    """The settings every trial of ``compare`` shares (the grid sets controller, UKF, rate, motion and seed)."""
    from .experiments.targeting_settings import TargetingSettings

    given = {"motion_model": args.motion_model, "robot": args.robot, "tracker_kind": args.tracker}
    base = TargetingSettings(**{k: v for k, v in given.items() if v})  # the options given; the rest its defaults
    return dataclasses.replace(base, phantom=_with_plant(base.phantom, args.plant or "realistic"))


def _suite(args: argparse.Namespace) -> tuple:
    """The scenarios of ``compare --suite DIR`` (every ``*.toml`` there, by name; or the files a pattern such as
    ``DIR/us-*.toml`` names), with the options given on the command line (plant, tracker, motion model, robot)
    overriding the files."""
    from .experiments.scenario import load_scenario

    folder = Path(args.suite)
    if folder.is_dir():
        files = sorted(folder.glob("*.toml"))
    else:
        files = sorted(p for p in folder.parent.glob(folder.name) if p.suffix == ".toml") \
            if folder.parent.is_dir() else []
    if not files:
        raise ParameterError("--suite", args.suite, "a directory holding scenario files (*.toml), or a pattern "
                             "naming some (DIR/us-*.toml)")
    given = {"tracker_kind": args.tracker, "motion_model": args.motion_model, "robot": args.robot}
    out = []
    for f in files:
        sc = load_scenario(f)
        sc = dataclasses.replace(sc, phantom=_with_plant(sc.phantom, args.plant))
        out.append(dataclasses.replace(sc, **{k: v for k, v in given.items() if v is not None}))
    return tuple(out)


def target_settings(args: argparse.Namespace):
    """Settings of ``target``: the ``--scenario`` file (or the defaults), then the options given on the command line."""
    from .experiments.scenario import load_scenario
    from .experiments.targeting_settings import TargetingSettings
    from .sim.faults import faults_from_names

    base = load_scenario(args.scenario) if args.scenario else TargetingSettings()
    given = {"controller": args.controller, "ukf": args.ukf, "rate_hz": args.rate, "motion": args.motion,
             "seed": args.seed, "motion_model": args.motion_model, "robot": args.robot,
             "faults": faults_from_names(args.faults) if args.faults is not None else None,
             "tracker_kind": args.tracker, "oracle": True if args.oracle else None}
    # without a scenario file the plant is compare's default, the realistic one (the estimator's own model class,
    # ``ideal``, only on request)
    plant = args.plant if args.plant is not None or args.scenario else "realistic"
    base = dataclasses.replace(base, phantom=_with_plant(base.phantom, plant))
    if args.tracker == "ultrasound" and args.rate is None and not args.scenario:  # the probe's volume rate
        given["rate_hz"] = base.ultrasound.scanner.probe.volume_rate_hz
    return dataclasses.replace(base, **{k: v for k, v in given.items() if v is not None})


def cmd_target(args: argparse.Namespace) -> int:
    from .experiments.targeting import run_targeting

    settings = target_settings(args)
    if args.animate and not args.animate.lower().endswith(".gif"):
        raise ParameterError("--animate", args.animate, "a .gif file name")
    if args.animate:
        parent = Path(args.animate).resolve().parent
        if not parent.is_dir():
            raise ParameterError("--animate", args.animate, f"a file in an existing directory ({parent} is missing)")
    result = run_targeting(settings)
    summary = result.summary()
    if args.out:
        written = result.save(args.out)
    if args.animate:
        from .plotting.targeting import animate_targeting

        animate_targeting(result, args.animate)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
        return 0
    s = settings
    sensing = "the oracle (the plant's truth)" if s.oracle else f"UKF {'on' if s.ukf else 'off'} ({s.motion_model})"
    frames = "ultrasound volumes" if s.tracker_kind == "ultrasound" else "images"
    print(f"targeting: {s.controller} control, {sensing}, {frames} at "
          f"{s.rate_hz:g} Hz, motion {s.motion}, seed {s.seed}; phantom K_T = "
          f"{summary['phantom']['stiffness_n_per_m2']:.0f} N/m²")
    print(f"target {s.target_depth_m * 1e3:.0f} mm deep, {s.target_lateral_m * 1e3:.1f} mm off the initial axis")
    print(f"{summary['end_reason']} after {summary['duration_s']:.1f} s: targeting error "
          f"{summary['targeting_error_mm']:.3f} mm ({'reached' if summary['reached'] else 'missed'}, < 1 mm)")
    print(f"max tissue stretch {summary['max_tissue_stretch_mm']:.2f} mm; "
          f"base path {summary['base_path_length_mm']:.1f} mm;"
          f" robot limits {'respected' if summary['limits_respected'] else 'EXCEEDED'}")
    print(f"model vs measured tip {summary['model_tip_error_mm'][0]:.2f} ± {summary['model_tip_error_mm'][1]:.2f} mm; "
          f"controller {summary['controller_ms']['median']:.2f} ms median, "
          f"{summary['controller_ms']['p95']:.2f} ms p95;"
          f" steps {summary['qp_status_counts']}")
    if args.out:
        print(f"wrote {len(written)} files to {args.out}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .experiments.comparison import ComparisonSettings, format_markdown, run_comparison

    motions = tuple(m for m in args.motions.split(",") if m)
    try:
        rates = tuple(float(r) for r in args.rates.split(",") if r)
    except ValueError:
        raise ParameterError("rates", args.rates, "comma-separated imaging rates, Hz", "compare") from None
    suite = _suite(args) if args.suite else ()
    ukf = {"both": (True, False), "on": (True,), "off": (False,)}[args.ukf]
    settings = ComparisonSettings(seeds=args.seeds, first_seed=args.first_seed, motions=motions, rates_hz=rates,
                                  workers=args.workers, base=_compare_base(args), suite=suite, ukf=ukf,
                                  floors=args.floors)
    t0 = time.perf_counter()
    result = run_comparison(settings, quiet=args.quiet or args.json)
    if args.out:
        written = result.save(args.out)
    if args.json:
        print(json.dumps(result.configurations, allow_nan=False))
        return 0
    what = f"{len(suite)} scenarios of {args.suite}, " if suite else ""
    print(f"controller comparison: {what}{len(settings.trials())} trials ({args.seeds} seeds per configuration), "
          f"{time.perf_counter() - t0:.0f} s")
    print(format_markdown(result))
    if args.out:
        print("wrote " + ", ".join(p.name for p in written) + f" to {args.out}")
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    from .experiments.progress import progress
    from .experiments.soak import SoakSettings, run_soak
    from .sim.faults import faults_from_names

    faults = faults_from_names(args.faults)
    # explicit options win, then --faults dropouts, then SoakSettings' (5 s every 60 s)
    default = SoakSettings().faults
    every = args.dropout_every if args.dropout_every is not None else \
        (faults.dropout_every_s or default.dropout_every_s)
    length = args.dropout if args.dropout is not None else (faults.dropout_s or default.dropout_s)
    faults = dataclasses.replace(faults, dropout_every_s=every, dropout_s=length)
    settings = SoakSettings(duration_s=args.duration, seed=args.seed, motion_model=args.motion_model, faults=faults)
    settings = dataclasses.replace(settings, phantom=_with_plant(settings.phantom, args.plant))
    total = int(math.ceil(round(settings.duration_s * settings.frame_rate_hz)
                          / round(settings.window_s * settings.frame_rate_hz)))
    with progress(total, args.quiet or args.json, "soak (simulated minutes)") as bar:
        result = run_soak(settings, on_window=lambda done, n: bar.update(1))
    summary = result.summary()
    if args.out:
        from .io.archive import save_arrays, write_json
        from .io.provenance import provenance

        out = Path(args.out)
        save_arrays(out / "soak-windows.npz", result.windows)
        write_json(out / "soak.json", {"summary": summary, "settings": settings.to_dict(), "provenance": provenance()})
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        off, tip = summary["offset_error_mm"], summary["tip_error_mm"]
        print(f"soak: {settings.duration_s:g} s simulated ({summary['frames']} frames, {settings.motion}, "
              f"UKF {settings.motion_model}, {faults.dropout_s:g} s dropout every {faults.dropout_every_s:g} s, "
              f"faults {args.faults}), wall {summary['seconds']:.0f} s")
        print(f"  lateral estimate error: mean {off['mean']:.3f} mm, worst minute {off['worst_window_mean']:.3f} mm, "
              f"max {off['max']:.3f} mm; drift {summary['drift_mm']:+.3f} mm (bound {summary['drift_bound_mm']:g})")
        print(f"  model tip error: mean {tip['mean']:.3f} mm, max {tip['max']:.3f} mm; estimate std "
              f"{summary['offset_std_mm'][0]:.3f}..{summary['offset_std_mm'][1]:.3f} mm")
        print(f"  resident memory {summary['rss_mb'][0]:.1f} -> {summary['rss_mb'][1]:.1f} MB "
              f"(growth {summary['memory_growth_mb']:.2f} MB, bound {summary['memory_bound_mb']:g})")
        print(f"  estimator: {summary['estimator_log']}")
        print("  PASSED" if result.passed else "  FAILED")
    return 0 if result.passed else 1


def cmd_report(args: argparse.Namespace) -> int:
    from .plotting.report import make_report

    written = make_report(args.dir)
    print(f"wrote {written[0]}" + (f" and {len(written) - 1} figures" if len(written) > 1 else ""))
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from .experiments.sweep import run_sweep
    from .experiments.sweep_results import format_summary, read_results, summarise_rows
    from .experiments.sweep_spec import load_sweep

    spec = load_sweep(args.spec)
    if args.plant is not None:
        spec = spec.with_plant(args.plant)
    if args.tracker is not None:
        spec = spec.with_tracker(args.tracker)
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise ParameterError("--workers", args.workers, "1 <= N <= 256")
    if args.bench:
        from .experiments.sweep import bench_engines

        res = bench_engines(spec)
        if args.json:
            print(json.dumps(res))
        else:
            for k, v in res.items():
                print(f"{k:<34} {v:10.3f}")
        return 0
    out = args.out or f"sweep-{spec.name}"
    run = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler, dask_local=args.dask_local,
                    resume=args.resume, series=args.series, quiet=args.quiet)
    if args.json:
        print(json.dumps({"ran": run.ran, "skipped": run.skipped, "failed": run.failed, "seconds": run.seconds,
                          "engine": run.engine, "summary": summarise_rows(read_results(out, spec))}, allow_nan=False))
        return 0
    print(f"sweep {spec.name}: {run.total} trials, {run.ran} run ({run.failed} failed), {run.skipped} skipped "
          f"as finished, {run.seconds:.1f} s on {run.engine}; results in {out}/")
    print(format_summary(summarise_rows(read_results(out, spec))))
    return 0


def _setting_help(settings, fields, name: str, text: str | None = None) -> str:
    """Help text of an option that sets ``name`` of a settings dataclass: its schema field's description (or
    ``text``) and unit, and the dataclass's default in brackets, so neither is typed twice."""
    field = next(f for f in fields if f.name == name)
    value = getattr(settings, name)
    shown = ("on" if value else "off") if isinstance(value, bool) else f"{value:g}" if isinstance(value, float) \
        else value
    return f"{text or field.doc}{', ' + field.unit if field.unit else ''} [{shown}]"


def _add_shape_command(sub: argparse._SubParsersAction) -> None:
    """The ``shape`` command's options."""
    p = sub.add_parser("shape", help="predict the needle shape for a scripted base motion")
    _add_model_args(p)
    p.add_argument("--steps", default=SCENARIOS[2],
                   help="comma-separated base moves: insert:D, shift-x:D, shift-y:D (m), rotate:DEG "
                        "[paper scenario 2: %(default)s]")
    p.add_argument("--plot", metavar="FILE", help="save two views of the needle and the deflection curve")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_shape)


def _add_codegen_command(sub: argparse._SubParsersAction) -> None:
    """The ``codegen`` command's options."""
    p = sub.add_parser("codegen", help="generate and compile the model functions into the cache")
    p.add_argument("--needle", action="append", help="needle(s) to build for [all shipped needles]")
    _add_discretisation_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_codegen)


def _add_bench_command(sub: argparse._SubParsersAction) -> None:
    """The ``bench`` command's options."""
    p = sub.add_parser("bench", help="benchmark the model (medians)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.set_defaults(func=cmd_bench)


def _add_track_command(sub: argparse._SubParsersAction, ts: TrackingSettings) -> None:
    """The ``track`` command's options."""
    p = sub.add_parser("track", help="tissue-motion tracking experiment (paper Section III-B, Table II)")
    p.add_argument("--motion", choices=PROFILES, default=ts.phantom.motion, help="phantom motion [%(default)s]")
    p.add_argument("--seed", type=int, default=ts.seed, help="seed of the phantom and the camera noise [%(default)s]")
    p.add_argument("--seeds", type=int, default=1, help="run N seeds from --seed and pool the frames [%(default)s]")
    p.add_argument("--rates", type=_rates, default=None,
                   help=f"imaging rates, Hz [{','.join(f'{r:g}' for r in ts.rates_hz)}; with --tracker ultrasound, "
                        f"its volume rate, {ts.ultrasound.scanner.probe.volume_rate_hz:g}]")
    p.add_argument("--motion-model", choices=MOTION_MODELS, default=ts.motion_model,
                   help="UKF process model [%(default)s]")
    p.add_argument("--depth", type=_finite_float("--depth"), default=ts.insertion_depth_m,
                   help="insertion depth, m [%(default)s]")
    p.add_argument("--faults", default="none", metavar="NAMES",
                   help="inject tracking faults: comma-separated among dropouts, outliers, nonfinite, spurious, "
                        "latency, or all [%(default)s]")
    p.add_argument("--save-recording", metavar="DIR",
                   help="with --tracker images: write the run as a recording folder (calibration, images, odometry); "
                        "with --tracker ultrasound: odometry and volumes (replayed by --ultrasound DIR); its truth "
                        "beside it in DIR.truth.npz")
    p.add_argument("--recording", metavar="DIR",
                   help="run the image tracker and the update cases on a recording folder instead of a simulation")
    p.add_argument("--animate", metavar="FILE.gif",
                   help="with --tracker images: a GIF of the tracked images (every 15th frame); with --tracker "
                        "ultrasound: of every volume's three slices")
    p.add_argument("--ultrasound", metavar="DIR",
                   help="detect the needle in a recorded sequence of tracked 3-D ultrasound volumes (DIR/volumes/*.mha "
                        "in the PLUS convention, with poses.csv and recording.toml) and run the update cases on it")
    p.add_argument("--points", metavar="FILE.csv",
                   help="run the update cases on points tracked by another system (t_s,arc_length_m|tip,x_m,y_m,z_m), "
                        "with poses.csv and recording.toml beside the file")
    p.add_argument("--tracker", choices=TRACKER_KINDS, default=ts.tracker_kind,
                   help="points: the plant's points with the filter's noise; images: rendered stereo images tracked "
                        "with OpenCV, the lab calibration and the model's search region; ultrasound: simulated 3-D "
                        "ultrasound volumes, the needle detected in the model's predicted region [%(default)s]")
    _add_plant_arg(p, "ideal")
    p.add_argument("--out", metavar="DIR", help="write figures (Fig. 3, Fig. 4), .npz time series and JSON")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_track)


def _add_target_command(sub: argparse._SubParsersAction, td: TargetingSettings) -> None:
    """The ``target`` command's options (their defaults and ranges from ``TARGETING_FIELDS``)."""
    from .experiments.targeting_settings import CONTROLLERS, TARGETING_FIELDS

    def target_help(name: str, text: str | None = None) -> str:
        return _setting_help(td, TARGETING_FIELDS, name, text)

    p = sub.add_parser("target", help="closed-loop targeting run (paper Section III-C, and MPC)",
                       description="Options given override the --scenario file; the others take its values "
                                   "(or the defaults in brackets).")
    p.add_argument("--scenario", metavar="FILE.toml",
                   help="targeting scenario file, e.g. sims/breathing-1hz.toml [defaults]")
    p.add_argument("--controller", choices=CONTROLLERS, help=target_help("controller"))
    p.add_argument("--ukf", action=argparse.BooleanOptionalAction, help=target_help("ukf"))
    p.add_argument("--rate", type=_finite_float("--rate"), help=target_help(
        "rate_hz", f"imaging rate, dividing the {td.control_rate_hz:g} Hz control rate"))
    p.add_argument("--motion", choices=PROFILES, help=target_help("motion"))
    p.add_argument("--seed", type=int, help=target_help("seed"))
    p.add_argument("--motion-model", choices=MOTION_MODELS, help=target_help("motion_model"))
    p.add_argument("--robot", help=target_help("robot"))
    p.add_argument("--faults", metavar="NAMES",
                   help="inject tracking faults into the closed loop, as for track --faults [none]")
    p.add_argument("--tracker", choices=TRACKER_KINDS, help=target_help(
        "tracker_kind", "points; images: rendered stereo images tracked with OpenCV in the UKF's predicted "
                        "region; ultrasound: simulated 3-D volumes at --rate (2 Hz), the needle detected in that "
                        "region"))
    _add_plant_arg(p, None, "the scenario's, or realistic as for compare")
    p.add_argument("--oracle", action="store_true",
                   help="the oracle floor: the controller and the guard get the plant's true tissue motion, tip, "
                        "target and obstacle instead of sensing (no UKF, no images)")
    p.add_argument("--out", metavar="DIR", help="write Fig. 5, paths, velocity figures, .npz and JSON")
    p.add_argument("--animate", metavar="FILE.gif", help="save an animation of the insertion (two views)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_target)


def _add_soak_command(sub: argparse._SubParsersAction) -> None:
    """The ``soak`` command's options (their defaults from ``SoakSettings``)."""
    from .experiments.soak_settings import SoakSettings

    sd = SoakSettings()
    p = sub.add_parser("soak", help="hours of tracking in breathing tissue with periodic dropouts (reliability)")
    p.add_argument("--duration", type=_finite_float("--duration"), default=sd.duration_s,
                   help="simulated time, s [%(default)s]")
    p.add_argument("--seed", type=int, default=sd.seed, help="seed [%(default)s]")
    p.add_argument("--motion-model", choices=MOTION_MODELS, default=sd.motion_model,
                   help="UKF process model [%(default)s]")
    p.add_argument("--dropout-every", type=_finite_float("--dropout-every"),
                   help=f"a tracking dropout starts every this many s [{sd.faults.dropout_every_s:g}]")
    p.add_argument("--dropout", type=_finite_float("--dropout"), help=f"dropout length, s [{sd.faults.dropout_s:g}]")
    p.add_argument("--faults", default="none", metavar="NAMES",
                   help="further faults, as for track --faults [%(default)s]")
    _add_plant_arg(p, "ideal")
    p.add_argument("--out", metavar="DIR", help="write soak.json and soak-windows.npz")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_soak)


def _add_report_command(sub: argparse._SubParsersAction) -> None:
    """The ``report`` command's options."""
    p = sub.add_parser("report", help="Markdown report with tables and figures from saved results")
    p.add_argument("dir", help="a directory written by track, target, compare or sweep (--out)")
    p.set_defaults(func=cmd_report)


def _add_compare_command(sub: argparse._SubParsersAction, td: TargetingSettings) -> None:
    """The ``compare`` command's options (their defaults from ``ComparisonSettings``)."""
    from .experiments.comparison_settings import ComparisonSettings

    cd = ComparisonSettings()
    p = sub.add_parser("compare", help="reactive vs predictive, UKF on/off, 30/1 Hz, per motion (the main job)")
    p.add_argument("--seeds", type=int, default=cd.seeds, help="seeds per configuration [%(default)s]")
    p.add_argument("--first-seed", type=int, default=cd.first_seed,
                   help="the first seed (seeds first .. first + seeds - 1) [%(default)s]")
    p.add_argument("--motions", default=",".join(cd.motions), help="motion profiles [%(default)s]")
    p.add_argument("--rates", default=",".join(f"{r:g}" for r in cd.rates_hz), help="imaging rates, Hz [%(default)s]")
    p.add_argument("--workers", type=int, default=cd.workers, help="processes [%(default)s]")
    p.add_argument("--ukf", choices=("both", "on", "off"), default="both",
                   help="configurations with the UKF update on, off, or both [%(default)s]")
    p.add_argument("--suite", metavar="DIR",
                   help="run every scenario file (*.toml) of DIR instead of --motions, each with its own motion, "
                        "plant, tracker and target (e.g. sims/scenarios), or the files a quoted pattern names "
                        "('sims/scenarios/us-*.toml')")
    p.add_argument("--floors", action="store_true",
                   help="also run the predictive controller as the oracle (target --oracle) per scenario and seed, "
                        "and judge each scenario by rule 2 against the larger of its oracle and perception floors")
    p.add_argument("--motion-model", choices=MOTION_MODELS, default=None,
                   help=f"UKF process model [{td.motion_model}, or the scenario's]")
    p.add_argument("--robot", default=None, help=f"robot parameter file [{td.robot}, or the scenario's]")
    p.add_argument("--tracker", choices=TRACKER_KINDS, default=None,
                   help=f"points, images (rendered stereo images tracked with OpenCV) or ultrasound (3-D volumes; "
                        f"its scenarios run at their own rate) [{td.tracker_kind}, or the scenario's]")
    _add_plant_arg(p, None, "realistic, or the scenario's")
    p.add_argument("--out", metavar="DIR", default="compare-results",
                   help="write compare.md, compare.json, Fig. 5 per motion or scenario and a summary figure per "
                        "scenario [%(default)s]")
    p.add_argument("--json", action="store_true", help="print the configurations as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compare)


def _add_sweep_command(sub: argparse._SubParsersAction) -> None:
    """The ``sweep`` command's options."""
    p = sub.add_parser("sweep", help="a grid of seeded targeting trials from a TOML file")
    p.add_argument("spec", help="sweep file (see sims/sweep-smoke.toml)")
    p.add_argument("--workers", type=int, help="local process pool size [CPU count]")
    eng = p.add_mutually_exclusive_group()
    eng.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask scheduler (tcp://host:port)")
    eng.add_argument("--dask-local", type=int, metavar="N", help="start a Dask LocalCluster of N workers")
    _add_plant_arg(p, None, "the file's plant grid or [plant] table, or ideal")
    p.add_argument("--tracker", choices=TRACKER_KINDS, default=None,
                   help="every trial's tracker: points, images or ultrasound (its volume rate the trial's rate_hz) "
                        "[the file's]")
    p.add_argument("--out", metavar="DIR", help="results directory [sweep-<name>]")
    p.add_argument("--resume", action="store_true", help="continue a sweep, skipping finished trials")
    p.add_argument("--series", action="store_true", help="also save each trial's time series (.npz)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--bench", action="store_true",
                   help="measure throughput: local pool with 1 and 2 workers, Dask LocalCluster with 2")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_sweep)


def _add_fit_kt_command(sub: argparse._SubParsersAction) -> None:
    """The ``fit-kt`` command's options."""
    p = sub.add_parser("fit-kt", help="fit K_T to a measured tip deflection curve")
    _add_model_args(p)
    p.add_argument("--steps", default=SCENARIOS[1], help="base motion of the insertion [%(default)s]")
    p.add_argument("--data", help="CSV file with columns depth_m, deflection_m")
    p.add_argument("--synthetic", type=_finite_float("--synthetic"), metavar="KT",
                   help="fit synthetic data made with this K_T (N/m²) instead of a file")
    p.add_argument("--noise", type=_finite_float("--noise"), default=1e-4,
                   help="std of the synthetic deflection noise, m [%(default)s]")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic noise [%(default)s]")
    p.add_argument("--plot", metavar="FILE")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit_kt)


def build_parser() -> argparse.ArgumentParser:
    """The ``mpc-needle`` parser: one sub-command per ``_add_<name>_command``."""
    from .experiments.targeting_settings import TargetingSettings
    from .experiments.tracking_settings import TrackingSettings

    td, ts = TargetingSettings(), TrackingSettings()
    parser = argparse.ArgumentParser(prog="mpc-needle", description="Flexible needle in moving soft tissue: "
                                     "shape prediction, tissue-motion estimation and steering (SI units).")
    version = sys.modules[__package__].__version__  # the package's, which imports this module
    parser.add_argument("--version", action="version", version=f"%(prog)s {version}",
                        help="print the version (CHANGELOG.md says what it changed) and exit")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_shape_command(sub)
    _add_codegen_command(sub)
    _add_bench_command(sub)
    _add_track_command(sub, ts)
    _add_target_command(sub, td)
    _add_soak_command(sub)
    _add_report_command(sub)
    _add_compare_command(sub, td)
    _add_sweep_command(sub)
    _add_fit_kt_command(sub)
    for command in sub.choices.values():  # option name -> its flag, for reporting library errors
        command.set_defaults(command_options={flag.lstrip("-"): flag for flag in _option_flags(command)})
    parser.subcommands = dict(sub.choices)  # name -> its parser
    return parser


def _option_flags(parser: argparse.ArgumentParser) -> list[str]:
    """The long option flags of a command, e.g. ``["--rate", "--seed", ...]``."""
    return [flag for action in parser._actions for flag in action.option_strings
            if flag.startswith("--") and flag != "--help"]


#: Library fields whose option is not named after them, per command (the others are matched by name).
_FIELD_OPTIONS = {
    "target": {"rate_hz": "--rate"},
    "track": {"rates_hz": "--rates", "insertion_depth_m": "--depth"},
    "soak": {"duration_s": "--duration", "dropout_every_s": "--dropout-every", "dropout_s": "--dropout"},
    "sweep": {"out_dir": "--out"},
    "shape": {"bevel_dir": "--bevel-dir", "segment_length_m": "--segment-length", "order": "--order",
              "cut_segment_length_m": "--cut-segment-length"},
}


def _as_option(exc: ParameterError, args: argparse.Namespace) -> ParameterError:
    """A library error about a field set by a command-line option, reported under that option.

    Errors about fields of input files (their field names are dotted paths, and their source the file)
    are reported as they are.
    """
    options = {dest.replace("-", "_"): flag for flag, dest in args.command_options.items()}
    option = _FIELD_OPTIONS.get(args.command, {}).get(exc.field) or options.get(exc.field)
    if option is None or "." in exc.field:
        return exc
    return ParameterError(option, exc.value, exc.allowed)


def normalise_argv(argv: list[str]) -> list[str]:
    """``--bevel-dir -y`` as ``--bevel-dir=-y``: argparse would take the value ``-y`` for an option."""
    out, it = [], iter(argv)
    for a in it:
        if a == "--bevel-dir":
            value = next(it, None)
            out.append(a if value is None else f"{a}={value}")
        else:
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mpc-needle`` console script."""
    parser = build_parser()
    args = parser.parse_args(normalise_argv(sys.argv[1:] if argv is None else list(argv)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            return int(args.func(args))
    except ParameterError as exc:
        print(f"mpc-needle: error: {_as_option(exc, args)}", file=sys.stderr)
        return 2
    except FloatingPointError as exc:
        print(f"mpc-needle: numerical failure: {exc}", file=sys.stderr)
        return 3
    except (RuntimeError, OSError) as exc:
        print(f"mpc-needle: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
