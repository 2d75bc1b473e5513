"""``mpc-needle bench``: medians of the model's hot paths, measured in one run.

Timings are wall-clock medians of individually timed calls from Python
(``time.perf_counter``), on whatever machine runs them; ratios are computed
from figures measured in the same run.  Nothing here asserts a target.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from ..errors import check_range
from ..model.codegen.build import cache_dir, load_functions
from ..model.codegen.layout import ShapeLayout
from ..model.insertion import run_steps
from ..model.needle_model import NeedleModel
from ..model.params import Discretisation, load_needle, load_tissue
from ..model.reference_kkt import solve_kkt
from ..sim.plant_settings import PLANT_PRESETS
from .blas import one_blas_thread

NEEDLE = "chiba-22g"
TISSUE = "gelatin-phantom"
DEPTH_M = 0.10
#: Base advance per timed update (5 mm/s at 1 kHz), m.
STEP_M = 5e-6
SEGMENT_COUNTS = (13, 26, 52, 104)

TARGETS = {
    "model_update_ms": "<= 0.010",
    "plant_update_ms": "<= 0.03",
    "tip_jacobian_ms": "<= 0.014",
    "vm_speedup_update": ">= 5",
    "vm_speedup_jacobian": ">= 5",
    "vm_speedup_shape_call": ">= 5",
    "vm_speedup_jacobian_call": ">= 5",
    "segments_ratio_104_13": "<= 10",
    "codegen_cold_s": "<= 60",
    "warm_start_s": "<= 1",
    "ukf_step_ms": "<= 0.2",
    "track_experiment_s": "<= 10",
    "predictive_step_ms": "<= 1.0",
    "predictive_step_p95_ms": "<= 2.0",
    "reactive_step_ms": "<= 0.05",
    "plant_update_realistic_ms": "<= 0.1",
    "target_run_s": "<= 2",
    "reactive_run_s": "<= 0.5",
    "compare_s": "<= 60",
    "plant_trial_ratio": "<= 1.5",
    "image_track_ms": "<= 1.5",
    "us_detect_ms": "<= 20",
    "us_region_speedup": ">= 3",
    "forecast_nrms_0.3s": "<= 0.3",
    "forecast_nrms_1s": "<= 0.5",
}


#: The rows of :func:`format_table`: label, key of the ``--json`` object, unit.
ROWS = [
    ("model update (geometry + cut path + solve)", "model_update_ms", "ms"),
    ("plant update (phantom: 5 mm segments, order 5, 0.5 mm cut path)", "plant_update_ms", "ms"),
    ("  of which the compiled shape call", "shape_call_only_ms", "ms"),
    ("tip Jacobian (6x6, AD through the solve)", "tip_jacobian_ms", "ms"),
    ("  of which the compiled Jacobian call", "jacobian_call_only_ms", "ms"),
    ("model update, CasADi VM", "vm_model_update_ms", "ms"),
    ("tip Jacobian, CasADi VM", "vm_tip_jacobian_ms", "ms"),
    ("shape call alone, CasADi VM", "vm_shape_call_ms", "ms"),
    ("Jacobian call alone, CasADi VM", "vm_jacobian_call_ms", "ms"),
    ("speed-up over VM, whole update", "vm_speedup_update", "x"),
    ("speed-up over VM, whole Jacobian", "vm_speedup_jacobian", "x"),
    ("speed-up over VM, shape call alone", "vm_speedup_shape_call", "x"),
    ("speed-up over VM, Jacobian call alone", "vm_speedup_jacobian_call", "x"),
    ("dense numpy KKT solve (eq. 8)", "numpy_kkt_update_ms", "ms"),
    ("update 104 / 13 segments", "segments_ratio_104_13", "x"),
    ("UKF predict + update, points every 5 mm", "ukf_step_ms", "ms"),
    ("tracking experiment, 600 frames, cases 1-5", "track_experiment_s", "s"),
    ("  the same with 30 Hz and 1 Hz images", "track_experiment_two_rates_s", "s"),
    ("reactive controller step, in a 10 cm run", "reactive_step_ms", "ms"),
    ("  p95", "reactive_step_p95_ms", "ms"),
    ("predictive step (rollout + QP, 13 steps in 6 blocks), in a run", "predictive_step_ms", "ms"),
    ("  p95", "predictive_step_p95_ms", "ms"),
    ("targeting run, 10 cm, MPC + UKF at 1 Hz, 1 kHz ruckig", "target_run_s", "s"),
    ("  the same with reactive control", "reactive_run_s", "s"),
    ("phantom step, ideal plant (30 Hz, 5 mm/s, manual, 7+ cm)", "plant_step_ms", "ms"),
    ("phantom step, realistic plant", "plant_update_realistic_ms", "ms"),
    ("MPC targeting run, realistic plant", "target_run_realistic_s", "s"),
    ("  over the ideal plant's (same run settings)", "plant_trial_ratio", "x"),
    ("default compare (48 trials, 2 workers, warm cache)", "compare_s", "s"),
    ("stereo frame: track + triangulate, region (no rendering)", "image_track_ms", "ms"),
    ("  the same, full frame", "image_track_full_ms", "ms"),
    ("stereo frame: rendering alone (the simulation's cost)", "image_render_ms", "ms"),
    ("  render + track + triangulate, region", "image_frame_ms", "ms"),
    ("  render + track + triangulate, full frame", "image_frame_full_ms", "ms"),
    ("  speed-up of tracking from the region", "image_region_speedup", "x"),
    ("ultrasound volume, simulated: 2 Hz sweep, 0.5 mm voxels (the simulation's cost)", "us_volume_ms", "ms"),
    ("  needle detection in the predicted region", "us_detect_ms", "ms"),
    ("  needle detection in the whole volume", "us_detect_full_ms", "ms"),
    ("  speed-up of detection from the region", "us_region_speedup", "x"),
    ("forecast nRMS 0.3 s ahead, breathing, 1 Hz feedback, default motion model", "forecast_nrms_0.3s", ""),
    ("  1 s ahead", "forecast_nrms_1s", ""),
    ("  best linear predictor from the truth's 1 Hz samples, 0.3 s ahead (same run)", "forecast_bound_nrms_0.3s", ""),
    ("  the same, 1 s ahead", "forecast_bound_nrms_1s", ""),
    ("  0.3 s ahead, 30 Hz feedback", "forecast_nrms_0.3s_30hz", ""),
    ("  1 s ahead, 30 Hz feedback", "forecast_nrms_1s_30hz", ""),
    ("  best linear predictor from the truth's 30 Hz samples, 0.3 s ahead", "forecast_bound_nrms_0.3s_30hz", ""),
    ("  the same, 1 s ahead", "forecast_bound_nrms_1s_30hz", ""),
    ("  0.3 s ahead, 1 Hz, periodic motion model", "forecast_periodic_nrms_0.3s", ""),
    ("  1 s ahead, 1 Hz, periodic motion model", "forecast_periodic_nrms_1s", ""),
    ("cold code generation + compile", "codegen_cold_s", "s"),
    ("warm start (fresh process incl. imports)", "warm_start_s", "s"),
    ("  of which loading the model in process", "warm_start_in_process_s", "s"),
]


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _inserted(disc: Discretisation | None = None, backend: str = "auto") -> NeedleModel:
    model = NeedleModel(load_needle(NEEDLE), load_tissue(TISSUE), disc, backend=backend)
    run_steps(model, f"insert:{DEPTH_M}")
    return model


def _update_ms(model: NeedleModel, repeats: int) -> float:
    R = model.rotation
    step = STEP_M * R[:, 2]
    state = {"p": model.position}

    def one() -> None:
        state["p"] = state["p"] + step
        model.update(state["p"], R)

    one()
    return _median_ms(one, repeats)


def _ukf_step_ms(model: NeedleModel, repeats: int) -> float:
    """One UKF predict + update with tracked points every 5 mm (tip included) at the current depth."""
    from ..estimation.ukf import TissueMotionEstimator

    st = model.state
    arcs = np.arange(model.needle.length_m, st.free_length_m, -5e-3)[::-1]
    pts = model.points_at(arcs, tissue_offset=np.array([1e-3, -5e-4, 0.0]))
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(0)
    noisy = [pts + rng.normal(0.0, 2.5e-4, pts.shape) for _ in range(8)]
    count = [0]

    def one() -> None:
        count[0] += 1
        est.step(noisy[count[0] % 8], arcs)

    one()
    return _median_ms(one, repeats)


def _track_experiment_s(repeats: int) -> dict:
    """Wall time of one 20 s tracking experiment (600 frames, cases 1-5, 30 Hz images), functions loaded."""
    from .functions import load_experiment_functions
    from .tracking import run_tracking
    from .tracking_settings import TrackingSettings

    settings = TrackingSettings(rates_hz=(30.0,))
    funs = load_experiment_functions(settings)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        run_tracking(settings, functions=funs)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    run_tracking(TrackingSettings(), functions=funs)
    return {"track_experiment_s": statistics.median(times), "track_experiment_two_rates_s": time.perf_counter() - t0}


def _image_bench(repeats: int) -> dict:
    """The image pipeline on one stereo frame of the phantom 8 cm deep (seed 0): rendering with the true cameras
    (``image_render_ms``, what the simulation pays), tracking with the lab calibration (``image_track_ms``, what
    a real set-up pays), with a search region (a prediction 0.3 mm off, σ = 0.3 mm: a UKF's) and without."""
    from ..sim.image_pipeline import ImagePipeline, ImagingSettings
    from ..sim.phantom import Phantom, PhantomSettings
    from .functions import load_experiment_functions
    from .tracking_settings import TrackingSettings

    plant = Phantom(PhantomSettings(motion="still", duration_s=20.0), seed=0,
                    functions=load_experiment_functions(TrackingSettings())[1])
    p0, R = plant.initial_pose()
    plant.step(16.0, p0 + 0.08 * R[:, 2], R)
    L = plant.needle.length_m
    pipe = ImagePipeline(ImagingSettings(calibration_seed=0), 0, needle_length_m=L,
                         needle_diameter_m=plant.needle.outer_diameter_m, surface_point_m=plant.model.surface_point,
                         surface_normal=plant.model.surface_normal)
    arcs = np.append(np.arange(L - 0.09, L, 2e-3), L)
    pred = (plant.model.points(arcs) + [3e-4, -2e-4, 1e-4], np.tile(np.eye(3) * 9e-8, (len(arcs), 1, 1)))
    front, side, _, _ = pipe.film(plant, pred)
    out = {"image_render_ms": _median_ms(lambda: pipe.render(plant), repeats),
           "image_frame_ms": _median_ms(lambda: pipe.film(plant, pred), repeats),
           "image_frame_full_ms": _median_ms(lambda: pipe.film(plant, None), repeats),
           "image_track_ms": _median_ms(lambda: pipe.tracker.track(front, side, pred), repeats),
           "image_track_full_ms": _median_ms(lambda: pipe.tracker.track(front, side, None), repeats)}
    out["image_region_speedup"] = out["image_track_full_ms"] / out["image_track_ms"]
    return out


def _ultrasound_bench(repeats: int) -> dict:
    """The simulated 3-D ultrasound probe on the phantom 8 cm deep (seed 0): simulating one volume
    (``us_volume_ms``, what the simulation pays) and detecting the needle in it (what a real set-up pays), in the
    predicted region (a prediction 0.3 mm off, σ = 0.3 mm: a UKF's) and in the whole volume."""
    from ..sim.phantom import Phantom, PhantomSettings
    from ..sim.ultrasound_probe import UltrasoundProbe
    from ..sim.ultrasound_settings import UltrasoundSettings
    from ..ultrasound.detection import detect_needle
    from ..ultrasound.region import search_tube
    from .functions import load_experiment_functions
    from .tracking_settings import TrackingSettings

    plant = Phantom(PhantomSettings(motion="still", duration_s=20.0), seed=0,
                    functions=load_experiment_functions(TrackingSettings())[1])
    p0, R = plant.initial_pose()
    plant.step(16.0, p0 + 0.08 * R[:, 2], R)
    L = plant.needle.length_m
    probe = UltrasoundProbe(UltrasoundSettings(), 0, period_s=1 / 30, surface_point_m=plant.model.surface_point,
                            surface_normal=plant.model.surface_normal, needle_diameter_m=plant.needle.outer_diameter_m)
    vol = probe.volume_at(16.0, plant)
    arcs = np.append(np.arange(L - 0.09, L, 2e-3), L)
    mean, cov = plant.model.points(arcs) + [3e-4, -2e-4, 1e-4], np.tile(np.eye(3) * 9e-8, (len(arcs), 1, 1))

    def region():
        return detect_needle(vol, L, mean[-1] - mean[0], search_tube(vol, mean, cov, margin_m=2e-3),
                             rng=np.random.default_rng(0))

    out = {"us_volume_ms": _median_ms(lambda: probe.volume_at(16.0, plant), max(3, repeats // 10)),
           "us_detect_ms": _median_ms(region, repeats),
           "us_detect_full_ms": _median_ms(lambda: detect_needle(vol, L, R[:, 2], rng=np.random.default_rng(0)),
                                           max(3, repeats // 5))}
    out["us_region_speedup"] = out["us_detect_full_ms"] / out["us_detect_ms"]
    return out


#: Interleaved pairs of MPC targeting runs (ideal and realistic plant, the realistic first in every other pair)
#: behind ``target_run_s``, ``target_run_realistic_s`` and ``plant_trial_ratio`` (one pair with ``--quick``).
PLANT_PAIRS = 3


def _control_bench(pairs: int = PLANT_PAIRS) -> dict:
    """Controller step times measured inside real targeting runs (10 cm, manual motion, UKF, 1 Hz images,
    30 Hz control, 1 kHz ruckig), and the wall times of the runs.

    The MPC run is timed ``pairs`` times (at least 1), each time beside the same run in the realistic plant,
    which goes first in every other pair: ``target_run_s`` and ``target_run_realistic_s`` are the medians of
    the two, and ``plant_trial_ratio`` the median of the pairs' ratios, so that a load on the machine during
    one run moves neither much.  The step times are the median and 95th percentile over the ideal plant's
    runs' steps (the runs are the same seeded trial, so they repeat the same steps).
    """
    from .functions import load_experiment_functions
    from .targeting import run_targeting
    from .targeting_settings import TargetingSettings

    check_range("pairs", pairs, 1, 100, "bench", integer=True)
    funs = load_experiment_functions(TargetingSettings())
    ideal = {ctrl: TargetingSettings(controller=ctrl, rate_hz=1.0, motion="manual", target_depth_m=0.10)
             for ctrl in ("reactive", "predictive")}
    real = replace(ideal["predictive"], phantom=replace(ideal["predictive"].phantom,
                                                        plant=PLANT_PRESETS["realistic"]))

    def timed(settings) -> tuple[float, np.ndarray]:
        t0 = time.perf_counter()
        r = run_targeting(settings, functions=funs)
        return time.perf_counter() - t0, r.series["controller_ms"][:-1]

    out = {}
    wall, steps = timed(ideal["reactive"])
    out["reactive_step_ms"] = float(np.median(steps))
    out["reactive_step_p95_ms"] = float(np.percentile(steps, 95))
    out["reactive_run_s"] = wall
    walls, real_walls, mpc_steps = [], [], []
    for i in range(pairs):
        if i % 2:
            real_walls.append(timed(real)[0])
        wall, steps = timed(ideal["predictive"])
        walls.append(wall)
        mpc_steps.append(steps)
        if not i % 2:
            real_walls.append(timed(real)[0])
    steps = np.concatenate(mpc_steps)
    out["predictive_step_ms"] = float(np.median(steps))
    out["predictive_step_p95_ms"] = float(np.percentile(steps, 95))
    out["target_run_s"] = statistics.median(walls)
    out["target_run_realistic_s"] = statistics.median(real_walls)
    out["plant_trial_ratio"] = statistics.median(r / w for r, w in zip(real_walls, walls))
    out["plant_trial_pairs"] = pairs
    return out


def _plant_step_ms(plant_name: str, repeats: int) -> float:
    """Median time of one phantom step (30 Hz, 5 mm/s insertion, manual motion) from 7 cm deep on, seed 0."""
    from ..sim.phantom import Phantom, PhantomSettings
    from .functions import load_experiment_functions
    from .tracking_settings import TrackingSettings

    plant = Phantom(PhantomSettings(duration_s=60.0, plant=PLANT_PRESETS[plant_name]), seed=0,
                    functions=load_experiment_functions(TrackingSettings())[1])
    p0, R = plant.initial_pose()
    state = {"k": 0}

    def one() -> None:
        t = state["k"] / 30.0
        plant.step(t, p0 + 0.005 * t * R[:, 2], R)
        state["k"] += 1

    for _ in range(420):  # 14 s: 7 cm deep (the timed steps go on to at most 12 cm of the 12.6 cm needle)
        one()
    return _median_ms(one, repeats)


def _forecast_bench(quick: bool = False) -> dict:
    """The motion model's forecast accuracy (:mod:`mpc_needle.experiments.forecast`): compare's breathing trial
    (realistic plant, reactive control, seed 0), at 1 Hz feedback with the default motion model, and (not with
    ``quick``) at 30 Hz with it and at 1 Hz with the periodic one; with the linear-predictor bound of the same
    runs (:func:`~mpc_needle.experiments.forecast.linear_forecast_bound`)."""
    from .comparison import ComparisonSettings
    from .forecast import forecast_accuracy

    base = replace(ComparisonSettings().base, motion="breathing", controller="reactive", seed=0)
    out = {}
    runs = [("", replace(base, rate_hz=1.0))]
    if not quick:
        runs += [("periodic", replace(base, rate_hz=1.0, motion_model="periodic")),
                 ("_30hz", replace(base, rate_hz=30.0))]
    for suffix, settings in runs:
        acc = forecast_accuracy(settings, (0.3, 1.0))
        prefix = "forecast_periodic" if suffix == "periodic" else "forecast"
        tail = "" if suffix == "periodic" else suffix
        out[f"{prefix}_nrms_0.3s{tail}"], out[f"{prefix}_nrms_1s{tail}"] = acc.nrms
        if suffix != "periodic":  # the bound is the run's truth's, the same for any motion model
            out[f"forecast_bound_nrms_0.3s{tail}"], out[f"forecast_bound_nrms_1s{tail}"] = acc.bound_nrms
    return out


def _compare_s() -> float:
    """Wall time of the README's main job, ``compare`` on its defaults (48 trials, 2 workers), code cached."""
    from .comparison import ComparisonSettings, run_comparison

    t0 = time.perf_counter()
    run_comparison(ComparisonSettings(), quiet=True)
    return time.perf_counter() - t0


#: Keys ``--quick`` leaves out (the table says "not run" for them).
QUICK_SKIPS = frozenset({"compare_s", "forecast_nrms_0.3s_30hz", "forecast_nrms_1s_30hz", "forecast_periodic_nrms_0.3s",
                         "forecast_periodic_nrms_1s", "forecast_bound_nrms_0.3s_30hz", "forecast_bound_nrms_1s_30hz"})


@one_blas_thread
def run_bench(quick: bool = False) -> dict:
    """Run all benchmarks and return the ``--json`` object."""
    reps = 200 if quick else 2000
    out: dict = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}}

    # cold code generation + compile, into an empty cache
    needle = load_needle(NEEDLE)
    disc = Discretisation()
    layout = ShapeLayout.for_needle(disc.segment_count(needle.length_m), disc.order, needle.length_m,
                                    disc.cut_segment_length_m)
    saved = os.environ.get("MPC_NEEDLE_CACHE")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MPC_NEEDLE_CACHE"] = tmp
        try:
            rep = load_functions(layout, "compiled").report
            out["codegen_cold_s"] = rep.seconds
        finally:
            if saved is None:
                os.environ.pop("MPC_NEEDLE_CACHE", None)
            else:
                os.environ["MPC_NEEDLE_CACHE"] = saved
    # warm start: load from the (now populated) user cache
    load_functions(layout, "compiled")
    t0 = time.perf_counter()
    NeedleModel(needle, load_tissue(TISSUE), disc, backend="compiled")
    out["warm_start_in_process_s"] = time.perf_counter() - t0
    code = ("import time; t = time.perf_counter(); import mpc_needle as m; "
            "m.NeedleModel(m.load_needle('chiba-22g'), m.load_tissue('gelatin-phantom'), backend='compiled'); "
            "print(time.perf_counter() - t)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    # the honest warm start: a fresh process (imports included) loading the cached library
    out["warm_start_s"] = float(proc.stdout.strip()) if proc.returncode == 0 else None

    model = _inserted()
    out["segments"] = model.layout.segments
    out["model_update_ms"] = _update_ms(model, reps)
    from ..sim.phantom import PhantomSettings

    out["plant_update_ms"] = _update_ms(_inserted(PhantomSettings().discretisation), reps)
    out["tip_jacobian_ms"] = _median_ms(model.tip_jacobian, reps)
    z, res, jac = model.inputs, np.zeros(model.layout.output_size), np.zeros(36)  # must outlive the calls
    calls = model.functions.bind(z, res, jac)
    out["shape_call_only_ms"] = _median_ms(calls.shape, reps)
    out["jacobian_call_only_ms"] = _median_ms(calls.tip_jacobian, reps)
    del calls

    vm = _inserted(backend="vm")
    vm_reps = max(50, reps // 10)
    out["vm_model_update_ms"] = _update_ms(vm, vm_reps)
    out["vm_tip_jacobian_ms"] = _median_ms(vm.tip_jacobian, vm_reps)
    zv, resv, jacv = vm.inputs, np.zeros(vm.layout.output_size), np.zeros(36)
    vcalls = vm.functions.bind(zv, resv, jacv)
    out["vm_shape_call_ms"] = _median_ms(vcalls.shape, vm_reps)
    out["vm_jacobian_call_ms"] = _median_ms(vcalls.tip_jacobian, vm_reps)
    del vcalls
    out["vm_speedup_update"] = out["vm_model_update_ms"] / out["model_update_ms"]
    out["vm_speedup_jacobian"] = out["vm_tip_jacobian_ms"] / out["tip_jacobian_ms"]
    out["vm_speedup_shape_call"] = out["vm_shape_call_ms"] / out["shape_call_only_ms"]
    out["vm_speedup_jacobian_call"] = out["vm_jacobian_call_ms"] / out["jacobian_call_only_ms"]

    z = model.inputs
    out["numpy_kkt_update_ms"] = _median_ms(lambda: solve_kkt(model.layout, z), max(20, reps // 50))

    seg = {}
    seg_jac = {}
    for n in SEGMENT_COUNTS:
        m = _inserted(Discretisation(segments=n))
        seg[str(n)] = _update_ms(m, max(100, reps // 4))
        seg_jac[str(n)] = _median_ms(m.tip_jacobian, max(100, reps // 4))
    out["segments_update_ms"] = seg
    out["segments_jacobian_ms"] = seg_jac
    out["segments_ratio_104_13"] = seg["104"] / seg["13"]
    out["ukf_step_ms"] = _ukf_step_ms(model, max(50, reps // 10))
    out["plant_step_ms"] = _plant_step_ms("ideal", 60 if quick else 240)
    out["plant_update_realistic_ms"] = _plant_step_ms("realistic", 60 if quick else 240)
    out.update(_track_experiment_s(1 if quick else 3))
    out.update(_control_bench(1 if quick else PLANT_PAIRS))
    out.update(_image_bench(50 if quick else 300))
    out.update(_ultrasound_bench(10 if quick else 50))
    out.update(_forecast_bench(quick))
    if not quick:
        out["compare_s"] = _compare_s()
    out["quick"] = quick
    out["cache_dir"] = str(cache_dir())
    out["targets"] = TARGETS
    return out


def format_table(res: dict) -> str:
    """Human-readable table of :func:`run_bench` results."""
    lines = [f"mpc-needle bench: {NEEDLE} at {DEPTH_M * 100:.0f} cm, {res['segments']} segments "
             f"(medians; {res['machine']['cpus']} CPUs)", ""]
    lines.append(f"{'quantity':<46}{'value':>12}  {'target':<8}")
    for label, key, unit in ROWS:
        val = res.get(key)
        if val is None:
            txt = "not run" if res.get("quick") and key in QUICK_SKIPS else "n/a"
        else:
            txt = f"{val:.4g} {unit}"
        lines.append(f"{label:<46}{txt:>12}  {TARGETS.get(key, '')}")
    lines.append("")
    lines.append("segments  update (ms)  Jacobian (ms)")
    for n in SEGMENT_COUNTS:
        upd, jac = res["segments_update_ms"][str(n)], res["segments_jacobian_ms"][str(n)]
        lines.append(f"{n:>8}  {upd:>11.4f}  {jac:>13.4f}")
    return "\n".join(lines)
