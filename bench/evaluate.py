"""Closed-loop evaluation: a controller in the loop with a plant under a scenario, batched.

One evaluation = an uncontrolled run and a controlled run of the same plant (same exciter drive,
same sensor-noise seed), ``warmup_s`` seconds discarded, then ``seconds`` scored. Batch row r uses
seed ``seed + r`` (its own exciter realisation; for ``perturbed:TIER`` its own plant member).

Loop at sample n (``agents.base``): u(n) = controller(y(n-1), x0(n)); u(n) clipped to +-2 V;
y(n) = plant([x0(n), u(n)]). A run is ``stable`` while every sensor stays finite and below
``UNBOUNDED_V``; an unbounded run stops there and is scored as such.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np

from agents.base import DRIVE_LIMIT_V, N_ACTUATORS, Controller, DesignContext
from bench import metrics
from plants.errors import BadInput

UNBOUNDED_V = 50.0  # sensor volts beyond which a loop counts as unbounded (ADC range is +-10 V)


# The loop's per-sample bookkeeping in two compiled calls (a dozen numpy calls cost ~30 us per sample at
# B = 64 on the 2-core VM, more than the plant step). Same arithmetic as plain numpy: casts, clips, compares.
@numba.njit(cache=True, nogil=True)
def _apply_drive(u, n, drives, fn, x0n, stable, limit_v):
    """u(n) (B, 4) as commanded -> drives[:, n] (non-finite entries set to 0, their rows marked unstable)
    and the plant's drive fn (B, 5) = [x0(n), clip(u(n), +-limit_v)]."""
    for b in range(u.shape[0]):
        fn[b, 0] = x0n[b]
        for a in range(u.shape[1]):
            x = np.float64(u[b, a])
            if not np.isfinite(x):
                x = 0.0
                stable[b] = False
            drives[b, n, a] = x
            fn[b, a + 1] = min(max(x, -limit_v), limit_v)


@numba.njit(cache=True, nogil=True)
def _store_sensors(y, n, sensors, stable, big_v):
    """y(n) (B, 4) -> sensors[:, n] and a new C-ordered copy of y (the controller's next input). A row with a
    non-finite sensor or one at or beyond +-big_v is marked unstable and its samples replaced (NaN -> 0,
    others clipped to +-big_v). Returns (copy, whether any row is still stable)."""
    out = np.empty(y.shape, y.dtype)
    for b in range(y.shape[0]):
        ok = True
        for j in range(y.shape[1]):
            if not abs(y[b, j]) < big_v:       # also NaN
                ok = False
        if not ok:
            stable[b] = False
        for j in range(y.shape[1]):
            x = y[b, j]
            if not ok:
                x = 0.0 if np.isnan(x) else min(max(x, -big_v), big_v)
            out[b, j] = x
            sensors[b, n, j] = x
    return out, stable.any()


@dataclass
class Run:
    """Signals of one run: x0 (B, T), sensors (B, T, 4), drives (B, T, 4) V (after clipping)."""

    x0: np.ndarray
    sensors: np.ndarray
    drives: np.ndarray
    stable: np.ndarray          # (B,) bool
    clipped_fraction: np.ndarray  # (B,) fraction of samples with any drive at the limit
    seconds_wall: float = 0.0
    info: dict = field(default_factory=dict)


def run_loop(plant, controller: Controller | None, x0: np.ndarray) -> Run:
    """Run ``plant`` (batch B) for T samples with exciter ``x0`` (B, T) V under ``controller``
    (None: uncontrolled, open loop). The plant is reset first."""
    b, t = x0.shape
    if plant.batch_size != b:
        raise ValueError(f"plant batch {plant.batch_size} != exciter batch {b}")
    plant.reset()
    t0 = time.perf_counter()
    if controller is None:
        drive = np.zeros((b, t, 5))
        drive[:, :, 0] = x0
        if plant.linear:
            y = plant.simulate(drive)
        else:
            y = np.empty((b, t, 4))
            for n in range(t):
                y[:, n] = plant.step(drive[:, n])
        stable = np.all(np.isfinite(y) & (np.abs(y) < UNBOUNDED_V), axis=(1, 2))
        return Run(x0, y, np.zeros((b, t, N_ACTUATORS)), stable, np.zeros(b), time.perf_counter() - t0)
    controller.reset(b)
    sensors = np.zeros((b, t, 4))
    drives = np.zeros((b, t, N_ACTUATORS))   # u(n) as commanded (non-finite set to 0), clipped after the loop
    stable = np.ones(b, bool)
    fn = np.zeros((b, 5))                    # the plant's drive at sample n: [x0(n), clip(u(n))]
    x0t = np.ascontiguousarray(x0.T)          # (T, B): x0t[n] is one contiguous row
    y_prev = np.zeros((b, 4))
    uses_ref = controller.uses_reference
    lim, big = DRIVE_LIMIT_V, UNBOUNDED_V
    shape_u = (b, N_ACTUATORS)
    for n in range(t):
        u = controller.step(y_prev, x0t[n] if uses_ref else None)
        if type(u) is not np.ndarray or u.shape != shape_u:
            drives[:, n] = u                  # raises if the shape is wrong
            u = drives[:, n]
        _apply_drive(u, n, drives, fn, x0t[n], stable, lim)
        y_prev, alive = _store_sensors(plant.step(fn), n, sensors, stable, big)
        if not alive:                         # every row unbounded: hold the last sample so scores say so
            sensors[:, n + 1:] = y_prev[:, None, :]
            drives[:, n + 1:] = drives[:, n:n + 1]
            break
    clipped = (np.abs(drives) >= lim).any(axis=2).sum(axis=1).astype(float)
    np.clip(drives, -lim, lim, out=drives)
    return Run(x0, sensors, drives, stable, clipped / t, time.perf_counter() - t0, controller.info())


@dataclass
class Evaluation:
    """Both runs and the scores of every batch row (``results``: the contract's JSON dicts)."""

    uncontrolled: Run
    controlled: Run
    results: list
    warmup_samples: int


MAX_ROW_SECONDS = 36_000.0
"""Most plant time one ``evaluate`` keeps (rows x seconds; 10 h at 1 kHz, about 6 GB for the two runs)."""


def check_run_size(seconds: float, warmup: float = 0.0, batch: int = 1, seed: int = 0,
                   names: tuple[str, str, str, str] = ("--seconds", "--warmup", "--batch", "--seed")) -> None:
    """Refuse (``BadInput``) a duration, batch or seed that ``evaluate`` cannot run: seconds > 0, warm-up
    >= 0 (s), batch >= 1, seed >= 0, and at most ``MAX_ROW_SECONDS`` of plant time in all. ``names``: what
    the messages call the four (the CLI options; a suite passes its own keys)."""
    n_sec, n_warm, n_batch, n_seed = names
    if not seconds > 0:
        raise BadInput(f"{n_sec} must be > 0, got {seconds}")
    if not warmup >= 0:
        raise BadInput(f"{n_warm} must be >= 0, got {warmup}")
    if batch < 1:
        raise BadInput(f"{n_batch} must be >= 1, got {batch}")
    if seed < 0:
        raise BadInput(f"{n_seed} must be >= 0, got {seed}")
    if batch * (warmup + seconds) > MAX_ROW_SECONDS:
        what, rows = ((f"{n_warm} + {n_sec}", "") if batch == 1
                      else (f"{n_batch} x ({n_warm} + {n_sec})", f"{batch} x "))
        raise BadInput(f"{what} must be at most {MAX_ROW_SECONDS:,.0f} s of plant time (both runs are kept in "
                       f"memory), got {rows}{warmup + seconds:g} s")


def evaluate(controller: str | Controller, plant: str = "fir", scenario: str = "sim1", seconds: float = 30.0,
             warmup: float = 5.0, seed: int = 0, batch: int = 1, model: str = "fir",
             options: dict | None = None) -> Evaluation:
    """Evaluate ``controller`` (a name or a built Controller) on ``plant`` under ``scenario``."""
    from agents.registry import make_controller
    from plants.registry import make_plant
    from plants.scenarios import make_scenario

    check_run_size(seconds, warmup, batch, seed)
    scen = make_scenario(scenario)
    plant_obj = make_plant(plant, batch_size=batch, seed=seed)
    fs = plant_obj.fs_hz
    n_warm = int(round(warmup * fs))
    n = n_warm + int(round(seconds * fs))
    x0 = scen.drive(n, fs, seed=seed, batch=batch)
    if isinstance(controller, Controller):
        ctrl = controller
    else:
        ctx = DesignContext(model=model, plant=plant, scenario=scenario, batch_size=batch, seed=seed, fs_hz=fs,
                            options=dict(options or {}))
        ctrl = make_controller(controller, ctx)
    unc = run_loop(plant_obj, None, x0)
    plant_obj.manual_seed(seed)  # same sensor noise in both runs
    ctl = run_loop(plant_obj, ctrl, x0)
    results = [score(ctrl.name, plant, scenario, seed + r, seconds, fs, unc, ctl, r, n_warm, scen)
               for r in range(batch)]
    return Evaluation(unc, ctl, results, n_warm)


def score(controller: str, plant: str, scenario: str, seed: int, seconds: float, fs: float,
          unc: Run, ctl: Run, row: int, n_warm: int, scen) -> dict:
    """The contract's ``evaluate --json`` document for batch row ``row``."""
    yu = unc.sensors[row, n_warm:]
    yc = ctl.sensors[row, n_warm:]
    ru, rc = metrics.rms(yu, axis=0), metrics.rms(yc, axis=0)
    peaks = metrics.psd_peaks(yu, yc, fs, scen.tones_hz if scen.tonal else (), scen.peak_band_hz)
    stable = bool(ctl.stable[row] and unc.stable[row])
    clean = lambda v: [float(x) if np.isfinite(x) else None for x in v]  # noqa: E731  JSON has no NaN
    result = {
        "controller": controller, "plant": plant, "scenario": scenario, "seed": int(seed),
        "seconds": float(seconds), "fs": float(fs),
        "rms": {"uncontrolled": clean(ru), "controlled": clean(rc),
                "reduction_pct": clean(metrics.reduction_pct(ru, rc))},
        "psd_peaks": [{k: (v if not isinstance(v, float) or np.isfinite(v) else None) for k, v in p.items()}
                      for p in peaks],
        "actuator_max_abs_v": float(np.max(np.abs(ctl.drives[row, n_warm:]))) if ctl.drives.size else 0.0,
        "stable": stable,
        "clipped_fraction": float(ctl.clipped_fraction[row]),
        "kind": "emulated experiment" if plant == "rig" else "simulation",
        "controller_info": ctl.info,
    }
    return result
