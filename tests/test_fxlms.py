"""FxLMS (feed-forward) and feedback FxLMS: oracle-style checks against the Wiener optimum."""
from __future__ import annotations

import numpy as np
import pytest

from agents.base import DesignContext
from agents.fxlms import FxLMS
from agents.fxlms_fb import FeedbackFxLMS
from agents.linear_models import plant_responses, wiener_feedforward
from bench.evaluate import run_loop
from plants.errors import BadInput
from plants.fir import FIRPlant

RNG = np.random.default_rng(1234)
TAPS = 12


def known_plant(sign: float = 1.0, delay: int = 1) -> np.ndarray:
    """(4, 5, 8) taps: random primary paths; secondary paths sign * (diagonal-dominant, delayed)."""
    rng = np.random.default_rng(7)
    w = np.zeros((4, 5, 8))
    w[:, 0, :] = rng.normal(0, 0.3, (4, 8))
    for j in range(4):
        for a in range(4):
            g = 1.0 if a == j else 0.15
            w[j, 1 + a, delay:delay + 2] = sign * g * np.array([1.0, 0.4])
    return w


def white_reference(n: int, seed: int = 0) -> np.ndarray:
    return 0.3 * np.random.default_rng(seed).standard_normal((1, n))


def ms(run, start):
    return float(np.mean(run.sensors[:, start:] ** 2))


def test_unknown_option_and_bad_secondary_path_are_refused():
    with pytest.raises(BadInput, match="unknown option 'mew'"):
        FxLMS(DesignContext(options={"mew": 0.1}))
    with pytest.raises(BadInput, match=r"shape \(4 sensors, 4 actuators, N\)"):
        FxLMS(secondary_path=np.zeros((4, 5, 10)))
    with pytest.raises(BadInput, match="NaN"):
        FeedbackFxLMS(secondary_path=np.full((4, 4, 10), np.nan))
    with pytest.raises(BadInput, match="must be a float"):
        FxLMS(DesignContext(options={"mu": "fast"}))


def test_fxlms_converges_to_the_wiener_solution():
    w = known_plant()
    n = 12000
    x0 = white_reference(n)
    d, r = plant_responses(FIRPlant(w), x0)
    w_opt, ms_opt = wiener_feedforward(d, r, TAPS, start=50)
    ctrl = FxLMS(DesignContext(options={"taps": TAPS, "mu": 0.1}), secondary_path=w[:, 1:])
    run = run_loop(FIRPlant(w), ctrl, x0)
    learned = ctrl.frozen_filters()[0]                                    # (4, taps)
    coef_err = np.linalg.norm(learned - w_opt.T) / np.linalg.norm(w_opt)
    assert coef_err < 0.1, coef_err
    residual = ms(run, n - 2000)
    uncontrolled = float(np.mean(d[:, n - 2000:] ** 2))
    assert residual < ms_opt + 0.02 * uncontrolled, (residual, ms_opt, uncontrolled)
    assert not ctrl.info()["diverged"]


def test_filtered_x_is_needed_where_plain_lms_fails():
    """Secondary paths with a sign flip and 3 samples of delay: FxLMS (reference filtered by the
    estimate) converges; plain LMS (estimate = identity, reference unfiltered) diverges."""
    w = known_plant(sign=-1.0, delay=3)
    x0 = white_reference(8000, seed=3)
    unc = run_loop(FIRPlant(w), None, x0)
    d, r = plant_responses(FIRPlant(w), x0)
    _, ms_opt = wiener_feedforward(d, r, TAPS, start=50)
    fx = FxLMS(DesignContext(options={"taps": TAPS, "mu": 0.1}), secondary_path=w[:, 1:])
    good = run_loop(FIRPlant(w), fx, x0)
    identity = np.zeros((4, 4, 1))
    identity[np.arange(4), np.arange(4), 0] = 1.0
    plain = FxLMS(DesignContext(options={"taps": TAPS, "mu": 0.1}), secondary_path=identity)
    bad = run_loop(FIRPlant(w), plain, x0)
    assert ms_opt < 0.7 * ms(unc, 6000)          # there is something to gain
    assert ms(good, 6000) < ms_opt + 0.03 * ms(unc, 6000)
    assert plain.info()["diverged"] or ms(bad, 6000) > ms(unc, 6000)
    assert np.all(np.isfinite(bad.drives))


def test_divergent_step_size_is_reported_and_bounded():
    w = known_plant()
    x0 = white_reference(3000, seed=5)
    ctrl = FxLMS(DesignContext(options={"taps": TAPS, "mu": 2.0, "normalised": False}), secondary_path=w[:, 1:])
    run = run_loop(FIRPlant(w), ctrl, x0)
    assert ctrl.info()["diverged"] is True
    assert np.all(np.isfinite(run.drives)) and np.all(np.isfinite(run.sensors))
    assert run.stable.all()                      # the guard acted before the loop went unbounded
    assert np.all(run.drives[:, -100:] == 0.0)   # the row was zeroed and frozen


def test_feedback_fxlms_cancels_a_tonal_disturbance_from_the_sensors_only():
    w = known_plant()
    t = np.arange(8000) / 1000.0
    x0 = (0.4 * np.sin(2 * np.pi * 52 * t) + 0.3 * np.sin(2 * np.pi * 58 * t + 1.0))[None]
    unc = run_loop(FIRPlant(w), None, x0)
    ctrl = FeedbackFxLMS(DesignContext(options={"taps": 16, "mu": 0.1}), secondary_path=w[:, 1:])
    assert ctrl.uses_reference is False
    run = run_loop(FIRPlant(w), ctrl, x0)
    assert ms(run, 6000) < 0.01 * ms(unc, 6000)


@pytest.mark.parametrize("precondition", [False, True])
@pytest.mark.parametrize("cls", [FxLMS, FeedbackFxLMS])
def test_frozen_realisation_reproduces_the_frozen_controller(cls, precondition):
    """The frozen controller's state space (pre-filter folded in) gives the kernels' drives."""
    w = known_plant()
    x0 = white_reference(3000, seed=9)
    ctrl = cls(DesignContext(options={"taps": 6, "mu": 0.02, "precondition": precondition}), secondary_path=w[:, 1:])
    run_loop(FIRPlant(w), ctrl, x0)
    learned = ctrl.core.w.copy()
    assert np.abs(learned).max() > 0
    ctrl.reset(1)
    ctrl.core.w[:] = learned
    ctrl.freeze()
    a, b, c, d = ctrl.frozen_state_space()
    rng = np.random.default_rng(2)
    q = np.zeros(a.shape[0])
    for _ in range(300):
        y = 0.01 * rng.standard_normal(4)
        x = 0.1 * rng.standard_normal()
        v = np.concatenate([y, [x]]) if cls.uses_reference else y
        u_ss = c @ q + d @ v
        q = a @ q + b @ v
        u = ctrl.step(y[None], np.array([x]) if cls.uses_reference else None)[0]
        np.testing.assert_allclose(u, u_ss, atol=1e-10)


def tone_residual(sensors: np.ndarray, f_hz: float, fs_hz: float = 1000.0) -> float:
    """RMS amplitude (V) of the f_hz component in sensors (T, 4), by projection on cos/sin."""
    t = np.arange(sensors.shape[0]) / fs_hz
    basis = np.stack([np.cos(2 * np.pi * f_hz * t), np.sin(2 * np.pi * f_hz * t)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, sensors, rcond=None)
    return float(np.sqrt(np.mean(coef ** 2)))


def test_whitener_equalises_a_strong_and_a_weak_tone():
    """Option whiten: after listening (no control), the prediction-error filter h makes the FxLMS
    reference's tones nearly equal in power, where the sensors have them 20 dB apart."""
    from scipy.signal import lfilter

    w = known_plant()
    t = np.arange(1500) / 1000.0
    x0 = (0.5 * np.sin(2 * np.pi * 52 * t) + 0.05 * np.sin(2 * np.pi * 58 * t + 1.0))[None]
    ctrl = FeedbackFxLMS(DesignContext(options={"whiten": 16, "whiten_seconds": 1.0}), secondary_path=w[:, 1:])
    run = run_loop(FIRPlant(w), ctrl, x0)
    assert np.all(run.drives[0, :1000] == 0.0)              # listening: no control
    h = ctrl.h_white[0]
    y = run_loop(FIRPlant(w), None, x0).sensors[0, 500:1500]
    raw = tone_residual(y, 58.0) / tone_residual(y, 52.0)
    white = lfilter(h, [1.0], y, axis=0)[100:]
    ratio = tone_residual(white, 58.0) / tone_residual(white, 52.0)
    assert raw < 0.15 and 0.3 < ratio < 3.0, (raw, ratio)


def test_frozen_whitened_controller_is_its_effective_imc_filters():
    """Frozen, the whitened controller is the FIR bank W * h in IMC form (what the C export runs)."""
    w = known_plant()
    x0 = white_reference(3000, seed=11)
    ctrl = FeedbackFxLMS(DesignContext(options={"taps": 6, "mu": 0.02, "whiten": 4, "whiten_seconds": 0.3}),
                         secondary_path=w[:, 1:])
    run_loop(FIRPlant(w), ctrl, x0)
    ctrl.freeze()
    ctrl.reset(1)                                   # frozen: filters and whitener are kept
    big_w, g = ctrl.effective_imc()
    assert big_w.shape == (4, 4, 6 + 4) and np.abs(big_w).max() > 0
    rng = np.random.default_rng(3)
    r_hist, u_hist = np.zeros((big_w.shape[2], 4)), np.zeros((g.shape[2], 4))
    for _ in range(300):
        y = 0.05 * rng.standard_normal(4)
        r = y - np.einsum("jak,ka->j", g, u_hist)
        r_hist = np.roll(r_hist, 1, axis=0)
        r_hist[0] = r
        want = np.einsum("oik,ki->o", big_w, r_hist)
        got = ctrl.step(y[None])[0]
        np.testing.assert_allclose(got, want, atol=1e-10)
        u_hist = np.roll(u_hist, 1, axis=0)
        u_hist[0] = np.clip(got, -2.0, 2.0)


def textbook_nfxlms(s_hat, taps, mu, mu_final, decay_samples, leakage, x0, errors):
    """Plain-numpy multichannel NFxLMS, written from the formulas (the oracle for the numba kernels):
    u_a(n) = sum_k w[k, a] x0(n - k); before pushing x0(n) adapt with e = ``errors[n]`` once the windows
    are full: w <- (1 - leakage) w - mu_n / (eps + ||R||^2) sum_j e_j R[:, j, :] with R[k, j, a] =
    (s_ja * x0)(n - 1 - k); mu_n = mu_final + (mu - mu_final) exp(-n_adapt / decay_samples)."""
    n_sec = s_hat.shape[2]
    x_hist = np.zeros(max(taps, n_sec))
    r_hist = np.zeros((taps, 4, 4))
    w = np.zeros((taps, 4))
    u = np.zeros((len(x0), 4))
    adapted = 0
    for n, x in enumerate(x0):
        if n >= taps + n_sec:
            mu_n = mu_final + (mu - mu_final) * np.exp(-adapted / decay_samples)
            step = mu_n / (1e-6 + np.sum(r_hist ** 2))
            w = (1 - leakage) * w - step * np.einsum("j,kja->ka", errors[n], r_hist)
            adapted += 1
        x_hist = np.concatenate([[x], x_hist[:-1]])
        r_hist = np.concatenate([np.einsum("jam,m->ja", s_hat, x_hist[:n_sec])[None], r_hist[:-1]])
        u[n] = x_hist[:taps] @ w
    return u, w


@pytest.mark.parametrize("filter_dtype, rtol", [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_the_kernels_compute_the_textbook_nfxlms(monkeypatch, filter_dtype, rtol):
    """The batched numba kernels (ring buffers, running power, step-size schedule, leakage) give the
    drives of the formulas to round-off, on a 50-tap random secondary path and open-loop errors; with the
    default float32 filtered-reference product, to 1e-4 relative."""
    from agents.fxlms import FxLMSCore

    monkeypatch.setattr(FxLMSCore, "FILTER_DTYPE", filter_dtype)
    rng = np.random.default_rng(5)
    s_hat = rng.normal(0, 0.2, (4, 4, 50))
    n, taps = 1500, 8
    x0 = rng.standard_normal(n)
    errors = 0.1 * rng.standard_normal((n, 4))
    opts = {"taps": taps, "mu": 0.05, "mu_final": 0.01, "mu_decay_s": 0.2, "leakage": 1e-4}
    ctrl = FxLMS(DesignContext(options=opts), secondary_path=s_hat)
    got = np.stack([ctrl.step(errors[k][None], x0[k:k + 1])[0] for k in range(n)])
    want, w_want = textbook_nfxlms(s_hat, taps, 0.05, 0.01, 200.0, 1e-4, x0, errors)
    assert np.abs(want).max() > 1e-3            # the filters did move
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=rtol * scale)
    np.testing.assert_allclose(ctrl.frozen_filters()[0], w_want.T, rtol=0, atol=rtol * np.abs(w_want).max())


@pytest.mark.parametrize("cls", [FxLMS, FeedbackFxLMS])
def test_batch_rows_are_independent_and_repeat_bit_for_bit(cls):
    """Row r of a batched run is the single-row run of row r's exciter to round-off (the kernels never mix
    rows; the float32 filtered-reference product may sum in another order for another batch size), and a
    second run repeats the first bit for bit."""
    w = known_plant()
    t = np.arange(3000) / 1000.0
    x0 = np.stack([0.3 * np.sin(2 * np.pi * f * t) + 0.05 * np.random.default_rng(k).standard_normal(t.size)
                   for k, f in enumerate((52.0, 55.0, 58.0))])
    ctx = DesignContext(batch_size=3, options={"taps": 8, "mu": 0.05})
    batched = run_loop(FIRPlant(w, batch_size=3), cls(ctx, secondary_path=w[:, 1:]), x0)
    again = run_loop(FIRPlant(w, batch_size=3), cls(ctx, secondary_path=w[:, 1:]), x0)
    single = run_loop(FIRPlant(w), cls(DesignContext(options=ctx.options), secondary_path=w[:, 1:]), x0[1:2])
    assert np.abs(batched.drives).max() > 0.01
    assert np.array_equal(batched.drives, again.drives)
    np.testing.assert_allclose(batched.drives[1], single.drives[0], rtol=0, atol=1e-6 * np.abs(single.drives).max())


def test_step_size_schedule_reaches_mu_final():
    w = known_plant()
    opts = {"taps": 8, "mu": 0.1, "mu_final": 0.01, "mu_decay_s": 0.5}
    ctrl = FeedbackFxLMS(DesignContext(options=opts), secondary_path=w[:, 1:])
    run_loop(FIRPlant(w), ctrl, white_reference(2000))
    adapted = 2000 - ctrl.core.warm_steps
    assert ctrl.core.mu_now == pytest.approx(0.01 + 0.09 * np.exp(-adapted / 500.0), rel=1e-9)
    with pytest.raises(BadInput, match="mu_final and mu_decay_s"):
        FxLMS(DesignContext(options={"mu_decay_s": -1.0}))
