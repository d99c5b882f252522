"""The residual loop: fit the baseline, test its validation residual, try every effect, keep the one
that explains most of the validation residual, and repeat until no test is significant or nothing
improves (at most ``max_effects`` effects)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.stats

from plants.diagnose import effects as fx
from plants.diagnose.fit import Block, Fitter, Model, Record, nmse
from plants.diagnose.tests_stats import TestResult, apply_level, run_tests
from plants.errors import BadInput
from plants.identify import MAX_REGRESSOR_BYTES
from plants.measurements import Measurement

ESTIMATE_FRACTION = 0.7
MIN_SAMPLES_PER_PARAMETER = 10


def min_samples(n_inputs: int, taps: int, estimate_fraction: float = ESTIMATE_FRACTION) -> int:
    """Shortest record diagnose accepts: the estimation part holds at least 10 samples per FIR
    coefficient of one output (n_inputs x taps) and the validation part at least 4 model windows."""
    n_est = MIN_SAMPLES_PER_PARAMETER * n_inputs * taps
    return int(max(math.ceil(n_est / estimate_fraction), math.ceil(4 * taps / (1 - estimate_fraction))))


@dataclass
class Step:
    """One state of the loop: the model, its validation NMSE per output, the tests on its residual."""

    model: Model
    nmse: np.ndarray
    residual_val: np.ndarray
    tests: list[TestResult]
    effect: dict | None = None


@dataclass
class Diagnosis:
    """The JSON document (``doc``) and what the report needs (``steps``, ``record``, ``fitter``)."""

    doc: dict
    steps: list[Step]
    record: Record
    fitter: Fitter = field(repr=False)


def _gain_z(r_old: np.ndarray, r_new: np.ndarray, var: np.ndarray, bw: int) -> tuple[float, np.ndarray]:
    """z statistic that the validation squared error went down (all outputs, and per output), with a
    Newey-West standard error of the per-sample difference."""
    d = (r_old ** 2 - r_new ** 2) / var  # (N, n_out)
    if not np.all(np.isfinite(d)):
        return -np.inf, np.full(d.shape[1], -np.inf)

    def z_of(x):
        n = x.shape[0]
        xc = x - x.mean()
        g0 = np.mean(xc * xc)
        lrv = g0
        for k in range(1, bw + 1):
            lrv += 2 * (1 - k / (bw + 1)) * np.mean(xc[k:] * xc[:-k])
        return float(x.mean() / np.sqrt(max(lrv, 1e-300) / n))

    return z_of(d.sum(axis=1)), np.array([z_of(d[:, o]) for o in range(d.shape[1])])


def diagnose_record(rec: Record, taps: int = 50, alpha: float = 0.01, max_effects: int = 4,
                    min_gain: float = 0.02, baseline_fir: bool = True, progress=None) -> Diagnosis:
    """Run the loop on a prepared record; see :func:`diagnose` for the arguments."""
    n_in, n_out = rec.U.shape[1], rec.Y.shape[1]
    val = rec.val
    fitter = Fitter(rec)
    blocks = [Block("fir", inp=i, start=0, ntaps=taps) for i in range(n_in)] if baseline_fir else []
    delay_lags = int(min(max(2 * taps, 100), (rec.T - rec.n_est) // 4))
    var_val = np.var(rec.Y[val], axis=0) + 1e-300
    bw = int(np.ceil(4 * ((rec.T - rec.n_est) / 100) ** (2 / 9)))
    say = progress or (lambda msg: None)

    def state(model: Model) -> Step:
        pred = model.predict(fitter, val)
        r = rec.Y[val] - pred
        err = nmse(rec.Y[val], pred)
        if not np.all(np.isfinite(r)):
            return Step(model, err, r, [])
        tests = run_tests(r, rec.U[val], rec.Y[val], pred, rec.fs_hz, taps, delay_lags)
        apply_level(tests, alpha)
        return Step(model, err, r, tests)

    step = state(fitter.fit(blocks))
    steps = [step]
    say(f"baseline: nmse {', '.join(f'{v:.4g}' for v in step.nmse)}")
    added: list[dict] = []
    kinds_used: set[tuple] = set()
    for k_step in range(max_effects):
        significant = [t for t in step.tests if t.significant]
        if not significant:
            break
        model = step.model
        cur = model.blocks
        est_pred = model.predict(fitter, rec.est, simulate=False)
        resid_est = rec.Y[rec.est] - est_pred
        base = np.concatenate([est_pred, model.predict(fitter, val)], axis=0)
        cands = _candidates(fitter, cur, significant, n_in, n_out, taps, delay_lags, resid_est,
                            base - rec.baseline, k_step)
        cands = [c for c in cands if c is not None and (c.kind in ("tone", "resonance")
                 or (c.kind, c.input, c.params.get("where")) not in kinds_used)]
        z_crit = float(scipy.stats.norm.isf(alpha / max(1, len(cands))))
        scored = []
        for c in cands:
            c.model = fitter.fit(c.blocks)
            pred = c.model.predict(fitter, val)
            err = nmse(rec.Y[val], pred)
            z, z_o = _gain_z(step.residual_val, rec.Y[val] - pred, var_val, bw)
            gain = float(np.sum(step.nmse - err))
            c.extra = {"nmse": err, "z": z, "z_o": z_o, "gain": gain}
            if np.all(np.isfinite(err)) and z > z_crit and gain > min_gain * float(np.sum(step.nmse)):
                scored.append(c)
        if not scored:
            say("no candidate effect improves the validation error significantly; stop")
            break
        best = max(scored, key=lambda c: c.extra["gain"])
        if best.per_output:
            # keep the effect only on the outputs it helps
            rel = (step.nmse - best.extra["nmse"]) / np.maximum(step.nmse, 1e-300)
            keep = [o for o in range(n_out) if best.extra["z_o"][o] > 2.0 and rel[o] > min_gain]
            if not keep:
                keep = [int(np.argmax(rel))]
            if len(keep) < n_out:
                kept = list(cur)
                for b in best.blocks:
                    if b in cur:
                        continue
                    if b.out is None:
                        kept += [replace(b, out=o) for o in keep]
                    elif b.out in keep:
                        kept.append(b)
                best.blocks = kept
                best.model = fitter.fit(best.blocks)
            channels = keep
        else:
            channels = None
        new_step = state(best.model)
        related = [t for t in step.tests if t.name in best.related_tests
                   and (best.input is None or t.input == best.input)
                   and (channels is None or t.output in channels)]
        pool = related or [t for t in step.tests if t.name == "whiteness"] or step.tests
        top = min(pool, key=lambda t: (t.p_value, -t.statistic))
        evidence = top.as_evidence(rec.input_names, rec.output_names)
        evidence["validation_gain_z"] = float(best.extra["z"])
        evidence["validation_gain_threshold"] = z_crit
        effect = {"kind": best.kind}
        if best.input is not None:
            effect["input"] = rec.input_names[best.input]
        if channels is not None:
            effect["channels"] = [rec.output_names[o] for o in channels]
        effect["params"] = {k: (float(v) if isinstance(v, float) else v) for k, v in best.params.items()}
        effect["evidence"] = evidence
        effect["nmse_after"] = [float(v) for v in new_step.nmse]
        new_step.effect = effect
        say(f"effect {len(added) + 1}: {best.kind} {effect.get('input', effect.get('channels', ''))} "
            f"{effect['params']} -> nmse {', '.join(f'{v:.4g}' for v in new_step.nmse)}")
        added.append(effect)
        kinds_used.add((best.kind, best.input, best.params.get("where")))
        steps.append(new_step)
        step = new_step
    doc = {
        "inputs": list(rec.input_names),
        "outputs": list(rec.output_names),
        "fs": float(rec.fs_hz),
        "samples": int(rec.T),
        "split": {"estimate": int(rec.n_est), "validate": int(rec.T - rec.n_est)},
        "nmse_before": [float(v) for v in steps[0].nmse],
        "nmse_after": [float(v) for v in steps[-1].nmse],
        "effects": added,
    }
    return Diagnosis(doc, steps, rec, fitter)


# which tests point at which candidate (per input: the test must concern that input)
_INPUT_TRIGGERS = {
    "delay": ("xcorr", "coherence"),
    "resonance": ("xcorr", "coherence", "line"),
    "saturation": ("amplitude_variance", "input_cube"),
    "cubic": ("input_cube", "amplitude_variance"),
    "even": ("input_square",),
}
_OUTPUT_TRIGGERS = {
    "cubic": ("prediction_cube", "output_cube", "input_cube", "amplitude_variance"),
    "even": ("prediction_square", "output_square", "input_square"),
    "tone": ("line",),
    "offset": ("mean", "drift"),
}


def _candidates(fitter, cur, significant, n_in, n_out, taps, delay_lags, resid_est, base, k_step):
    """The candidate effects that the significant tests point at; every candidate when only the
    unspecific whiteness test fired."""
    names = {t.name for t in significant}
    specific = names - {"whiteness"}

    def wanted_input(kind, i):
        if not specific:
            return True
        return any(t.name in _INPUT_TRIGGERS[kind] and (t.input is None or t.input == i) for t in significant)

    def wanted_output(kind):
        return not specific or bool(names & set(_OUTPUT_TRIGGERS[kind]))

    cands = []
    for i in range(n_in):
        if wanted_input("delay", i):
            cands.append(fx.delay_candidate(fitter, cur, i, taps, delay_lags))
        if wanted_input("resonance", i):
            cands.append(fx.resonance_candidate(fitter, cur, i, taps, delay_lags))
        if wanted_input("saturation", i):
            cands.append(fx.saturation_candidate(fitter, cur, i))
        if wanted_input("cubic", i):
            cands.append(fx.input_power_candidate(cur, i, "cubic"))
        if wanted_input("even", i):
            cands.append(fx.input_power_candidate(cur, i, "even"))
    for kind in ("cubic", "even"):
        if wanted_output(kind):
            cands.append(fx.output_power_candidate(cur, base, kind, k_step))
            cands.append(fx.feedback_power_candidate(cur, n_out, taps, kind))
    if wanted_output("tone"):
        cands.append(fx.tone_candidate(fitter, cur, resid_est))
    if wanted_output("offset"):
        cands.append(fx.offset_candidate(cur))
    return cands


def diagnose(measurement: Measurement, taps: int = 50, *, baseline_prediction: np.ndarray | None = None,
             estimate_samples: int | None = None, alpha: float = 0.01, max_effects: int = 4,
             min_gain: float = 0.02, progress=None, full: bool = False):
    """Diagnose what a linear model leaves unexplained in a measurement.

    Args:
        measurement: the record (inputs (T, n_in), outputs (T, n_out), fs_hz).
        taps: FIR length of the baseline (and of the FIR-shaped effects), samples.
        baseline_prediction: (T, n_out) volts, a prior model's prediction to study instead of the FIR
            baseline: the loop starts from ``outputs - baseline_prediction`` and effects augment it.
        estimate_samples: samples of the estimation part (default: the first 70 %).
        alpha: family-wise significance level of the residual tests at each step.
        max_effects: most effects added.
        min_gain: an effect must cut the summed validation NMSE by at least this fraction.
        progress: callable(str) for progress lines.
        full: return the :class:`Diagnosis` (with the steps for a report) instead of the document.

    Returns:
        The contract's ``diagnose --json`` document (a dict), or the Diagnosis when ``full``.

    Raises:
        BadInput: a record too short for the taps or the split (the minimum is stated), one whose
            regressors would exceed ``MAX_REGRESSOR_BYTES``, no input that varies, or a constant output column.
    """
    m = measurement
    T, n_in = m.inputs.shape
    if not isinstance(taps, (int, np.integer)) or taps < 1:
        raise BadInput(f"--taps {taps!r}: must be a positive whole number of samples")
    need = min_samples(n_in, int(taps))
    if T < need:
        raise BadInput(f"{m.path}: the record has {T} samples; diagnose with --taps {taps} and {n_in} input(s) "
                       f"needs at least {need} ({MIN_SAMPLES_PER_PARAMETER} estimation samples per FIR "
                       f"coefficient, {int(ESTIMATE_FRACTION * 100)} % of the record estimates)")
    nbytes = 8 * T * int(taps)  # one input's lagged columns over the whole record
    if nbytes > MAX_REGRESSOR_BYTES:
        raise BadInput(f"{m.path}: --taps {taps} on {T} samples needs {nbytes / 2**30:.1f} GiB of regressor "
                       f"columns per input; at most {MAX_REGRESSOR_BYTES / 2**30:g} GiB (fewer taps or a shorter record)")
    # an undriven input (a single-input record of a 5-input rig) is fine, but not every input undriven;
    # a constant output has no NMSE
    if np.all(np.ptp(m.inputs, axis=0) == 0):
        raise BadInput(f"{m.path}: every input column is constant: nothing to fit")
    flat = np.flatnonzero(np.ptp(m.outputs, axis=0) == 0)
    if flat.size:
        raise BadInput(f"{m.path}: output column {m.output_names[flat[0]]!r} is constant "
                       f"({m.outputs[0, flat[0]]:g}): nothing to fit")
    n_est = int(estimate_samples) if estimate_samples is not None else int(ESTIMATE_FRACTION * T)
    if not (MIN_SAMPLES_PER_PARAMETER * n_in * taps <= n_est <= T - 4 * taps):
        raise BadInput(f"{m.path}: estimation part of {n_est} samples is outside "
                       f"[{MIN_SAMPLES_PER_PARAMETER * n_in * taps}, {T - 4 * taps}] for --taps {taps}")
    if baseline_prediction is not None:
        b = np.asarray(baseline_prediction, dtype=np.float64)
        if b.shape != m.outputs.shape or not np.all(np.isfinite(b)):
            raise BadInput(f"baseline_prediction: shape {b.shape} (finite values) expected {m.outputs.shape}")
    else:
        b = np.zeros_like(m.outputs)
    rec = Record(np.asarray(m.inputs, float), np.asarray(m.outputs, float), float(m.fs_hz), n_est, b,
                 list(m.input_names), list(m.output_names))
    d = diagnose_record(rec, taps=int(taps), alpha=alpha, max_effects=max_effects, min_gain=min_gain,
                        baseline_fir=baseline_prediction is None, progress=progress)
    return d if full else d.doc
