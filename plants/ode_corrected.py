"""``ode-corrected``: the paper's 3-DOF model after the residual loop added what it lacked.

The loop (``residual_loop``) closes the story of the paper's failed model on the shipped rig records:
predict every record with the model, study the residual on the held-out last 30 % of each record,
name the physical effect that explains most of it, add exactly that effect, refit, repeat. Candidate
effects, each a physical augmentation of the state-space model:

- ``resonance``: a flexible mode (frequency, damping) found where the residual-to-input frequency
  response peaks with significant coherence; its participation (a rank-1 mode shape: input gains
  times sensor gains) is fitted by least squares on the estimation part;
- ``delay``: whole samples of transport delay on every drive (latency);
- ``lag``: a first-order force lag on every drive (coil dynamics), time constant from a grid.

An effect is kept only if it lowers the summed validation NMSE by more than ``MIN_GAIN`` of it.
The result is written (deterministically) by::

    python -m plants.ode_corrected      # plants/data/ode_corrected.npz and ode_corrected.md

``make_ode_corrected_plant`` loads it as a plant of the family.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from plants.base import N_INPUTS, N_OUTPUTS
from plants.errors import BadInput
from plants.statespace import StateSpacePlant

DATA_DIR = Path(__file__).resolve().parent / "data"
CORRECTED_FILE = DATA_DIR / "ode_corrected.npz"
REPORT_FILE = DATA_DIR / "ode_corrected.md"
SPLIT = 0.7
MIN_GAIN = 0.02
LAG_GRID_S = (0.0005, 0.00075, 0.001, 0.00125, 0.0015, 0.002, 0.003)
COMMAND = "python -m plants.ode_corrected"


@dataclass(frozen=True)
class Mode:
    frequency_hz: float
    damping: float
    input_gain: tuple = ()    # (5,) generalised force per drive volt (mode-shape units)
    sensor_gain: tuple = ()   # (4,) sensor volts per unit modal acceleration


@dataclass(frozen=True)
class Correction:
    """The effects added to the 3-DOF model."""

    modes: tuple = ()
    delay_samples: int = 0
    lag_s: float = 0.0


def build(correction: Correction, fs_hz: float = 1000.0):
    """Discrete (A, B, C, D) of the corrected model in the plants' convention
    (x(n+1) = A x + B u, y(n) = C x(n+1) + D u)."""
    import control

    from plants.ode import ode_continuous

    ode = ode_continuous()
    a, b, c, d = (np.asarray(m) for m in (ode.A, ode.B, ode.C, ode.D))
    blocks_a, blocks_b, blocks_c, blocks_d = [a], [b], [c], d.copy()
    for m in correction.modes:
        w = 2 * np.pi * m.frequency_hz
        am = np.array([[0.0, 1.0], [-w * w, -2 * m.damping * w]])
        bm = np.vstack([np.zeros(N_INPUTS), np.asarray(m.input_gain)])
        cm = np.outer(m.sensor_gain, am[1])           # sensor gain x modal acceleration
        dm = np.outer(m.sensor_gain, m.input_gain)
        blocks_a.append(am)
        blocks_b.append(bm)
        blocks_c.append(cm)
        blocks_d = blocks_d + dm
    from scipy.linalg import block_diag

    a_all = block_diag(*blocks_a)
    b_all = np.vstack(blocks_b)
    c_all = np.hstack(blocks_c)
    d_all = blocks_d
    if correction.lag_s > 0:  # drives -> first-order lag -> forces that drive everything above
        n = a_all.shape[0]
        tau = correction.lag_s
        a_all = np.block([[a_all, b_all], [np.zeros((N_INPUTS, n)), -np.eye(N_INPUTS) / tau]])
        b_all = np.vstack([np.zeros((n, N_INPUTS)), np.eye(N_INPUTS) / tau])
        c_all = np.hstack([c_all, d_all])
        d_all = np.zeros_like(d_all)
    sysd = control.c2d(control.ss(a_all, b_all, c_all, d_all), 1.0 / fs_hz, method="zoh")
    a_d, b_d, c_d, d_d = (np.asarray(m) for m in (sysd.A, sysd.B, sysd.C, sysd.D))
    k = correction.delay_samples
    if k:
        # register z_1..z_{k+1} of past drives (z_j(n) = u(n-j)); the dynamics take z_k = u(n-k);
        # the extra slot z_{k+1}(n+1) = u(n-k) serves the feedthrough in the end-of-sample output
        n = a_d.shape[0]
        nz = (k + 1) * N_INPUTS
        a_z = np.zeros((nz + n, nz + n))
        b_z = np.zeros((nz + n, N_INPUTS))
        b_z[:N_INPUTS] = np.eye(N_INPUTS)
        for j in range(1, k + 1):
            a_z[j * N_INPUTS:(j + 1) * N_INPUTS, (j - 1) * N_INPUTS:j * N_INPUTS] = np.eye(N_INPUTS)
        a_z[nz:, (k - 1) * N_INPUTS:k * N_INPUTS] = b_d
        a_z[nz:, nz:] = a_d
        c_z = np.zeros((N_OUTPUTS, nz + n))
        c_z[:, nz:] = c_d
        c_z[:, k * N_INPUTS:nz] = d_d
        return a_z, b_z, c_z, np.zeros((N_OUTPUTS, N_INPUTS))
    return a_d, b_d, c_d, d_d


def simulate(a, b, c, d, u: np.ndarray) -> np.ndarray:
    """Drives (T, 5) or (B, T, 5) -> sensors (T, 4) or (B, T, 4), stepped exactly in the plants'
    convention (high-order transfer functions would be ill-conditioned)."""
    batch = u[None] if u.ndim == 2 else u
    out = StateSpacePlant(a, b, c, d, batch_size=batch.shape[0]).simulate(batch)
    return out[0] if u.ndim == 2 else out


def _mode_regressor(u: np.ndarray, frequency_hz: float, damping: float, lag_s: float, delay: int,
                    fs_hz: float = 1000.0) -> np.ndarray:
    """Modal acceleration of a unit mode driven by one drive u (T,), through the lag and delay."""
    import control
    from scipy.signal import lfilter, ss2tf

    w = 2 * np.pi * frequency_hz
    a = np.array([[0.0, 1.0], [-w * w, -2 * damping * w]])
    b = np.array([[0.0], [1.0]])
    c = a[1:2].copy()
    d = np.array([[1.0]])
    if lag_s > 0:
        a = np.block([[a, b], [np.zeros((1, 2)), -np.ones((1, 1)) / lag_s]])
        b = np.array([[0.0], [0.0], [1.0 / lag_s]])
        c = np.hstack([c, d])
        d = np.zeros((1, 1))
    s = control.c2d(control.ss(a, b, c, d), 1.0 / fs_hz, method="zoh")
    ad, bd, cd, dd = (np.asarray(m) for m in (s.A, s.B, s.C, s.D))
    num, den = ss2tf(ad, bd, cd @ ad, cd @ bd + dd)
    r = lfilter(num[0], den, u)
    if delay:
        r = np.concatenate([np.zeros(delay), r[:-delay]])
    return r


@dataclass
class Data:
    """Single-input records: drives (T, 5), sensors (T, 4), the driven input, the split index."""

    u: list
    y: list
    driven: list
    n_est: list
    fs_hz: float = 1000.0


def load_data(records) -> Data:
    u, y, driven, n_est = [], [], [], []
    for r in records:
        active = [i for i in range(N_INPUTS) if np.std(r.inputs[:, i]) > 0]
        if len(active) != 1:
            continue
        u.append(r.inputs)
        y.append(r.outputs)
        driven.append(active[0])
        n_est.append(int(SPLIT * len(r.inputs)))
    if len(set(driven)) != N_INPUTS:
        raise BadInput("the residual loop needs one single-input record per drive x0..x4")
    return Data(u, y, driven, n_est, float(records[0].fs_hz))


_BASE_CACHE: dict = {}


def _base_residuals(data: Data, lag_s: float, delay: int) -> list:
    """Residuals of the 3-DOF model with that lag and delay, per record (cached)."""
    key = (id(data), lag_s, delay)
    if key not in _BASE_CACHE:
        abcd = build(Correction(lag_s=lag_s, delay_samples=delay), data.fs_hz)
        pred = simulate(*abcd, np.stack(data.u))
        _BASE_CACHE[key] = [y - p for y, p in zip(data.y, pred)]
    return _BASE_CACHE[key]


def fit_participation(data: Data, shapes, lag_s: float, delay: int) -> tuple[Correction, float]:
    """Least-squares mode participations for modes of given (frequency, damping), on top of the
    3-DOF model with that lag and delay: per record the residual of each sensor is regressed on the
    modes' responses to the driven input (estimation part), then each mode's 4 x 5 gain matrix is
    reduced to its rank-1 mode shape (SVD). Returns the correction and its estimation-part error
    (summed over records of the mean NMSE over sensors)."""
    base = Correction(lag_s=lag_s, delay_samples=delay)
    residuals = _base_residuals(data, lag_s, delay)
    if not shapes:
        return base, _error(residuals, [None] * len(residuals), data)
    gains = np.zeros((len(shapes), N_OUTPUTS, N_INPUTS))
    regs_all = []
    for u, res, i, n in zip(data.u, residuals, data.driven, data.n_est):
        regs = np.stack([_mode_regressor(u[:n, i], f, z, lag_s, delay, data.fs_hz) for f, z in shapes], axis=1)
        coef, *_ = np.linalg.lstsq(regs, res[:n], rcond=None)  # (modes, 4)
        gains[:, :, i] = coef
        regs_all.append(regs)
    modes, low_rank = [], np.zeros_like(gains)
    for k, ((f, z), g) in enumerate(zip(shapes, gains)):
        uu, sv, vt = np.linalg.svd(g)
        sensor, inp = uu[:, 0] * np.sqrt(sv[0]), vt[0] * np.sqrt(sv[0])
        low_rank[k] = np.outer(sensor, inp)
        modes.append(Mode(float(f), float(z), tuple(float(v) for v in inp), tuple(float(v) for v in sensor)))
    fits = [regs @ low_rank[:, :, i] for regs, i in zip(regs_all, data.driven)]
    return replace(base, modes=tuple(modes)), _error(residuals, fits, data)


def _error(residuals, fits, data: Data) -> float:
    tot = 0.0
    for res, fit, y, n in zip(residuals, fits, data.y, data.n_est):
        e = res[:n] if fit is None else res[:n] - fit
        d = y[:n]
        tot += float(np.mean(np.sum(e**2, axis=0) / np.sum((d - d.mean(axis=0)) ** 2, axis=0)))
    return tot


FREQ_STEP_HZ = 0.1
DAMPING_GRID = (0.01, 0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.07)


def refine(data: Data, shapes: list, lag_s: float, delay: int, which=None, span_hz: float = 1.0):
    """Grid-refine each mode's (frequency, damping) in turn (others fixed): the nonlinear part of
    the least-squares fit. Returns (shapes, correction, estimation error)."""
    shapes = list(shapes)
    for k in (range(len(shapes)) if which is None else which):
        best = None
        f0 = shapes[k][0]
        for f in np.arange(f0 - span_hz, f0 + span_hz + 1e-9, FREQ_STEP_HZ):
            for z in DAMPING_GRID:
                trial = shapes[:k] + [(round(float(f), 2), z)] + shapes[k + 1:]
                c, e = fit_participation(data, trial, lag_s, delay)
                if best is None or e < best[0]:
                    best = (e, trial, c)
        shapes = best[1]
    c, e = fit_participation(data, shapes, lag_s, delay)
    return shapes, c, e


def validation_nmse(data: Data, corr: Correction) -> np.ndarray:
    """(records, 4) NMSE of the model's free-run prediction on each record's held-out part."""
    pred = simulate(*build(corr, data.fs_hz), np.stack(data.u))
    out = []
    for p, y, n in zip(pred, data.y, data.n_est):
        d = y[n:]
        out.append(np.sum((d - p[n:]) ** 2, axis=0) / np.sum((d - d.mean(axis=0)) ** 2, axis=0))
    return np.array(out)


def _resonance_peak(data: Data, corr: Correction) -> dict:
    """Where the residual's frequency response to the driven input peaks with significant coherence
    (estimation parts, Welch 1024 samples)."""
    from scipy.signal import coherence, csd, welch

    pred = simulate(*build(corr, data.fs_hz), np.stack(data.u))
    acc, coh_min, n_seg = None, None, None
    for u, y, p, i, n in zip(data.u, data.y, pred, data.driven, data.n_est):
        res = (y - p)[:n]
        f, pxx = welch(u[:n, i], fs=data.fs_hz, nperseg=1024)
        _, pxr = csd(u[:n, i][:, None], res, fs=data.fs_hz, nperseg=1024, axis=0)
        _, coh = coherence(u[:n, i][:, None], res, fs=data.fs_hz, nperseg=1024, axis=0)
        h2 = np.abs(pxr) ** 2 / np.maximum(pxx[:, None], 1e-300) ** 2
        acc = h2.sum(axis=1) if acc is None else acc + h2.sum(axis=1)
        coh_min = coh.min(axis=1) if coh_min is None else np.minimum(coh_min, coh.min(axis=1))
        n_seg = 2 * n // 1024 - 1
    alpha = 0.01
    threshold = 1 - alpha ** (1 / max(n_seg - 1, 1))
    band = (f >= 45) & (f <= 65) & (coh_min > threshold)
    if not band.any():
        return {}
    k = np.flatnonzero(band)[np.argmax(acc[band])]
    return {"frequency_hz": float(f[k]), "coherence_min": float(coh_min[k]), "threshold": float(threshold),
            "segments": int(n_seg)}


def residual_loop(records=None, max_effects: int = 3, progress=print) -> dict:
    """Run the loop on the shipped rig records (or ``records``); return the report document."""
    from plants.identify import shipped_records

    data = load_data(records if records is not None else shipped_records())
    corr = Correction()
    err = validation_nmse(data, corr)
    steps = [{"effect": None, "nmse_per_output": err.mean(axis=0).tolist(), "nmse_mean": float(err.mean())}]
    progress(f"3-DOF model: validation NMSE per output {np.round(err.mean(axis=0), 3).tolist()}")
    shapes: list = []
    for _ in range(max_effects):
        cands = []
        peak = _resonance_peak(data, corr)
        if peak:
            new_shapes, c, _ = refine(data, shapes + [(peak["frequency_hz"], 0.03)], corr.lag_s,
                                      corr.delay_samples, which=[len(shapes)], span_hz=1.5)
            cands.append(("resonance", c, new_shapes, {"frequency_hz": new_shapes[-1][0], "damping": new_shapes[-1][1]}, peak))
        s_d, c_d, _ = refine(data, shapes, corr.lag_s, corr.delay_samples + 1)
        cands.append(("delay", c_d, s_d, {"samples": corr.delay_samples + 1}, {}))
        if corr.lag_s == 0:
            trials = [refine(data, shapes, t, corr.delay_samples) + (t,) for t in LAG_GRID_S]
            s_l, c_l, _, tau = min(trials, key=lambda tr: tr[2])
            cands.append(("lag", c_l, s_l, {"tau_s": tau}, {}))
        scored = [(validation_nmse(data, c),) + cand for cand in cands for c in [cand[1]]]
        e_new, kind, c_new, s_new, params, ev = min(scored, key=lambda s: s[0].mean())
        gain = err.mean() - e_new.mean()
        if gain <= MIN_GAIN * err.mean():
            progress(f"no candidate lowers the validation NMSE by more than {100 * MIN_GAIN:.0f} %: stop")
            break
        corr, err, shapes = c_new, e_new, s_new
        steps.append({"effect": {"kind": kind, "params": params, "evidence": ev},
                      "modes": [list(sh) for sh in shapes],
                      "nmse_per_output": err.mean(axis=0).tolist(), "nmse_mean": float(err.mean())})
        progress(f"+ {kind} {params} (modes {shapes}): validation NMSE per output {np.round(err.mean(axis=0), 3).tolist()}")
    return {"correction": _correction_json(corr), "steps": steps, "split": SPLIT,
            "records": [f"rig_x{i}" for i in data.driven]}


def _correction_json(c: Correction) -> dict:
    return {"modes": [m.__dict__ for m in c.modes], "delay_samples": c.delay_samples, "lag_s": c.lag_s}


def _correction_from_json(doc: dict) -> Correction:
    return Correction(tuple(Mode(m["frequency_hz"], m["damping"], tuple(m["input_gain"]), tuple(m["sensor_gain"]))
                            for m in doc["modes"]), int(doc["delay_samples"]), float(doc["lag_s"]))


def make_ode_corrected_plant(batch_size: int = 1, dtype=np.float64) -> StateSpacePlant:
    """The ``ode-corrected`` plant (from ``plants/data/ode_corrected.npz``)."""
    if not CORRECTED_FILE.is_file():
        raise BadInput(f"{CORRECTED_FILE} is missing: make it with `{COMMAND}`")
    with np.load(CORRECTED_FILE, allow_pickle=False) as z:
        corr = _correction_from_json(json.loads(str(z["correction"])))
    a, b, c, d = build(corr)
    return StateSpacePlant(a, b, c, d, batch_size=batch_size, dtype=dtype, name="ode-corrected")


def _report_markdown(doc: dict) -> str:
    names = ["d1", "d2", "d3", "d4"]
    lines = ["# ode-corrected: what the 3-DOF model lacked", "",
             f"Made by `{COMMAND}` from the shipped rig records (emulated). NMSE of the free-run "
             "prediction on the held-out last 30 % of each single-input record, averaged over the five "
             "records, per sensor.", "",
             "| step | effect | " + " | ".join(names) + " | mean |", "|---|---|" + "---|" * 5]
    for k, st in enumerate(doc["steps"]):
        if st["effect"] is None:
            eff = "3-DOF model (the paper's)"
        else:
            modes = ", ".join(f"{f:.2f} Hz / {100 * z:.1f} %" for f, z in st.get("modes", []))
            eff = f"+ {st['effect']['kind']} {st['effect']['params']}; modes now: {modes}"
        lines.append(f"| {k} | {eff} | " + " | ".join(f"{100 * v:.1f} %" for v in st["nmse_per_output"])
                     + f" | {100 * st['nmse_mean']:.1f} % |")
    lines += ["", "For comparison, the emulator's truth (unknown to the loop): in-band mode 54.3 Hz with 3 % "
              "damping, torsion mode 38 Hz, one sample of latency plus 0.8-1.3 ms coil lags. The loop sees only "
              "45-65 Hz (the records are 50-60 Hz noise), so the latency and the coil lag appear together as one "
              "first-order lag, and the out-of-band modes as one effective mode below the band.", "",
              "Evidence for a resonance: the residual's coherence with the driven input at the peak "
              "frequency exceeds the 1 % significance threshold on every record and sensor."]
    for st in doc["steps"]:
        if st["effect"] and st["effect"]["evidence"]:
            ev = st["effect"]["evidence"]
            lines.append(f"- {st['effect']['kind']}: peak at {ev['frequency_hz']:.2f} Hz, minimum coherence "
                         f"{ev['coherence_min']:.3f} > threshold {ev['threshold']:.3f} ({ev['segments']} segments)")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    from plants.fileio import atomic_save_npz, atomic_write_text

    ap = argparse.ArgumentParser(description="Run the residual loop on the ODE model and write ode-corrected.")
    ap.add_argument("--report-only", action="store_true", help="rewrite the markdown from the stored result")
    args = ap.parse_args(argv)
    if args.report_only:
        with np.load(CORRECTED_FILE, allow_pickle=False) as z:
            atomic_write_text(REPORT_FILE, _report_markdown(json.loads(str(z["report"]))))
        return
    doc = residual_loop()
    atomic_save_npz(CORRECTED_FILE, correction=np.str_(json.dumps(doc["correction"], sort_keys=True)),
                    report=np.str_(json.dumps(doc, sort_keys=True)), note=np.str_(f"made by `{COMMAND}`"))
    atomic_write_text(REPORT_FILE, _report_markdown(doc))
    print(f"wrote {CORRECTED_FILE} and {REPORT_FILE}")


if __name__ == "__main__":
    main()
