"""LQR / LQG: gains against scipy's Riccati solver and dlqe, stability, bad input, frozen realisations.

A short FIR design model (the shipped plant's first 6 taps) keeps the Riccati equations small."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from agents.base import DesignContext
from agents.lqr import LQG, LQR
from plants.errors import BadInput
from plants.fir import FIRPlant
from plants.registry import design_model_weights
from plants.statespace import StateSpacePlant

SMALL = design_model_weights("fir")[:, :, :6]


@pytest.fixture(scope="module")
def lqg():
    return LQG(DesignContext(), model_weights=SMALL)


@pytest.fixture(scope="module")
def lqr():
    return LQR(DesignContext(), plant=FIRPlant(SMALL))


def test_lqr_gain_equals_scipy_riccati(lqr):
    a = lqr.a.toarray()
    b, c, d = lqr.b, lqr.c, lqr.d
    rho = lqr.options["effort_weight"]
    q, r, n = c.T @ c, d.T @ d + rho * np.eye(4), c.T @ d
    p = scipy.linalg.solve_discrete_are(a, b, q, r, s=n)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a + n.T)
    np.testing.assert_allclose(lqr.k, k, rtol=1e-6, atol=1e-9)


def test_closed_loops_are_stable(lqr, lqg):
    for ctrl in (lqr, lqg):
        a = ctrl.a.toarray()
        assert np.max(np.abs(np.linalg.eigvals(a - ctrl.b @ ctrl.k))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(lqg.a.toarray() - lqg.l @ lqg.c))) < 1.0


def test_kalman_steady_state_gain_matches_dlqe(lqg):
    from filterpy.kalman import KalmanFilter

    a = lqg.a.toarray()
    nz = a.shape[0]
    kf = KalmanFilter(dim_x=nz, dim_z=4)
    kf.F, kf.H = a, lqg.c
    kf.Q = lqg.g @ lqg.g.T * lqg.qn
    kf.R = lqg.rn * np.eye(4)
    kf.P = np.eye(nz) * 0.1
    for _ in range(20000):   # lightly damped resonator poles: the Riccati recursion settles slowly
        kf.predict()
        kf.update(np.zeros(4))
    # dlqe's gain is the predictor's: L = A K_filter; the recursion settles to 0.1 % of the largest gain
    np.testing.assert_allclose(a @ kf.K, lqg.l, rtol=0, atol=1e-3 * np.abs(lqg.l).max())
    # it solves the filter Riccati equation (doubling: residual 1e-8 of the equation's terms, where
    # scipy's QZ reaches 1e-11) and gives scipy's gain to 1e-6
    p = lqg.p_kf
    gain = a @ p @ lqg.c.T @ np.linalg.inv(lqg.c @ p @ lqg.c.T + kf.R)
    residual = a @ p @ a.T - p - gain @ (lqg.c @ p @ a.T) + kf.Q
    assert np.abs(residual).max() <= 1e-8 * np.abs(a @ p @ a.T).max()
    np.testing.assert_allclose(lqg.l, gain, rtol=0, atol=1e-9 * np.abs(lqg.l).max())
    p_qz = scipy.linalg.solve_discrete_are(a.T, lqg.c.T, kf.Q, kf.R)
    l_qz = a @ p_qz @ lqg.c.T @ np.linalg.inv(lqg.c @ p_qz @ lqg.c.T + kf.R)
    np.testing.assert_allclose(lqg.l, l_qz, rtol=0, atol=1e-6 * np.abs(lqg.l).max())


def test_bad_input_is_refused():
    with pytest.raises(BadInput, match="simulation plants only"):
        LQR(DesignContext(plant="rig"))
    unstable = StateSpacePlant(np.diag([1.1, 0.5]), np.ones((2, 5)), np.ones((4, 2)), np.zeros((4, 5)))
    with pytest.raises(BadInput, match="unstable"):
        LQR(DesignContext(), plant=unstable)
    with pytest.raises(BadInput, match="unknown option 'rho'"):
        LQG(DesignContext(options={"rho": 1.0}), model_weights=SMALL)
    with pytest.raises(BadInput, match=r"shape \(4, 5, N\)"):
        LQG(DesignContext(), model_weights=np.zeros((4, 4, 6)))


def test_lqr_on_its_plant_reduces_a_tonal_disturbance():
    """A lighter effort weight than the default (this 6-tap plant's actuators are weak: with 0.1 the
    LQ trade-off keeps 26 % of the disturbance power) cancels most of a 55 Hz tone within +-2 V."""
    from bench.evaluate import run_loop

    t = np.arange(4000) / 1000.0
    x0 = (0.3 * np.sin(2 * np.pi * 55 * t))[None]
    plant = FIRPlant(SMALL)
    unc = run_loop(plant, None, x0)
    ctl = run_loop(plant, LQR(DesignContext(options={"effort_weight": 0.01}), plant=FIRPlant(SMALL)), x0)
    assert np.abs(ctl.drives).max() < 2.0
    assert np.mean(ctl.sensors[:, 2000:] ** 2) < 0.2 * np.mean(unc.sensors[:, 2000:] ** 2)


@pytest.mark.parametrize("which", ["lqr", "lqg"])
def test_frozen_realisation_reproduces_the_controller(which, lqr, lqg):
    ctrl = {"lqr": lqr, "lqg": lqg}[which]
    ctrl.reset(1)
    a, b, c, d = ctrl.frozen_state_space()
    rng = np.random.default_rng(4)
    q = np.zeros(a.shape[0])
    for _ in range(200):
        y = 1e-5 * rng.standard_normal(4)   # small: the drives stay unclipped, the map is linear
        x = 1e-5 * rng.standard_normal()
        v = np.concatenate([y, [x]]) if ctrl.uses_reference else y
        u_ss = c @ q + d @ v
        q = a @ q + b @ v
        u = ctrl.step(y[None], np.array([x]) if ctrl.uses_reference else None)[0]
        assert np.all(np.abs(u) < 2.0)
        np.testing.assert_allclose(u, u_ss, rtol=0, atol=1e-4 * np.abs(u_ss).max() + 1e-15)   # round-off only


def full_kalman_recursion(ctrl, ys):
    """The textbook LQG on the whole augmented state, z^(n) = A z^ + B s + L (y - C z^ - D s),
    u = -K z^(n), s = clip(u): the reference the observer-form ``step`` must equal."""
    a = ctrl.a.toarray()
    z, s, out = np.zeros(a.shape[0]), np.zeros(4), []
    for y in ys:
        z = a @ z + ctrl.b @ s + ctrl.l @ (y - ctrl.c @ z - ctrl.d @ s)
        u = -ctrl.k @ z
        s = np.clip(u, -2.0, 2.0)
        out.append(u)
    return np.array(out)


@pytest.mark.parametrize("order", [0, 12])
def test_step_equals_the_full_kalman_recursion_with_clipped_drives(order):
    """``step`` (observer form: exciter states filtered, drive history exact; or a balanced truncation
    with all states filtered) equals the full-state recursion sample by sample, also while the drives
    sit on the +-2 V limit."""
    ctrl = LQG(DesignContext(options={"model_order": order}), model_weights=SMALL)
    a = ctrl.form[0]
    assert a.shape[0] == (5 + len(ctrl.ar) if order == 0 else order + len(ctrl.ar)) < 4 * 5 + len(ctrl.ar) + 1
    assert np.max(np.abs(np.linalg.eigvals(a))) < 1.0            # the estimator is stable
    ys = 0.5 * np.random.default_rng(8).standard_normal((400, 4))
    want = full_kalman_recursion(ctrl, ys)
    ctrl.reset(1)
    got = np.array([ctrl.step(y[None])[0] for y in ys])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-8 * max(1.0, np.abs(want).max()))
    assert np.sum(np.abs(want).max(axis=1) > 2.0) > 10            # the clipped regime was exercised


def test_balanced_truncation_to_the_hankel_rank_is_exact_in_band():
    """model_order: truncating the shipped FIR's 245-state realisation to its Hankel rank (the
    singular values beyond it are zero) keeps the 50-60 Hz response to 1e-5; far fewer states do not
    (documented in agents/lqr.py)."""
    from agents.lqr import fir_realisation, reduce_fir_realisation

    w = design_model_weights("fir")
    real = fir_realisation(w)
    hsv = reduce_fir_realisation(*real, 10)[4]
    assert np.all(np.diff(hsv) <= 1e-9 * hsv[0])                 # descending
    rank = int(np.sum(hsv > 1e-9 * hsv[0]))
    a, b, c, d, _ = reduce_fir_realisation(*real, rank)
    for f_hz in range(50, 61):
        zi = np.exp(2j * np.pi * f_hz / 1000.0)
        exact = np.einsum("jik,k->ji", w, zi ** -np.arange(w.shape[2]))
        red = d + c @ np.linalg.solve(zi * np.eye(a.shape[0]) - a, b)
        assert np.abs(red - exact).max() <= 1e-5 * np.abs(exact).max()


def test_stable_compensator_takes_the_least_sensor_noise_whose_compensator_is_stable():
    """The design-time rule (option stable_compensator): on the ode-corrected model the default
    design's compensator has poles outside the unit circle; the rule raises sensor_noise_v by
    eighth-decades to the first whose compensator is stable, and the step before it is not."""
    from agents.lqr import compensator_radius, kalman_gain

    default = LQG(DesignContext(model="ode-corrected"))
    assert default.info()["sensor_noise_design_v"] == 1e-3
    assert default.info()["spectral_radius_compensator"] > 1.0
    ruled = LQG(DesignContext(model="ode-corrected", options={"stable_compensator": True}))
    info = ruled.info()
    k = round(8 * np.log10(info["sensor_noise_design_v"] / 1e-3))
    assert k >= 1 and np.isclose(info["sensor_noise_design_v"], 1e-3 * 10 ** (k / 8))
    assert info["spectral_radius_compensator"] < 1.0
    assert np.isclose(info["spectral_radius_compensator"],
                      np.abs(np.linalg.eigvals(ruled.frozen_state_space()[0])).max())
    before = 1e-3 * 10 ** ((k - 1) / 8)
    l_before = kalman_gain(ruled.a, ruled.c, ruled.g, ruled.qn, before ** 2)[0]
    assert compensator_radius(ruled.a, ruled.b, ruled.c, ruled.d, ruled.k, l_before) >= 1.0


def test_ode_corrected_lqg_with_a_stable_compensator_reduces_every_sensor_on_the_rig():
    """Sim-to-real (emulated experiment): designed on the residual loop's corrected model, the
    default LQG amplifies the vibration on the rig; with the stable-compensator rule it lowers
    every sensor's RMS by more than half (30 s: 73-76 %, leaderboard/sim2real.md)."""
    from bench.evaluate import evaluate

    rms = {}
    for label, opts in (("default", {}), ("stable", {"stable_compensator": True})):
        ev = evaluate("lqg", plant="rig", scenario="sim1", seconds=4.0, warmup=2.0, model="ode-corrected",
                      options=opts)
        rms[label] = np.array(ev.results[0]["rms"]["reduction_pct"])
    assert (rms["default"] < 0).all(), rms
    assert (rms["stable"] > 50).all(), rms


def test_a_3dof_design_that_controls_its_own_model_amplifies_the_rig():
    """The paper's Section 5, as an emulated experiment: the LQG designed on the 3-DOF model with an
    effort weight low enough to act (1e-5; the default 0.1 suits fir's 6x larger actuator gains)
    removes most of its own model's 55 Hz response, and on the rig it amplifies the vibration
    (30 s: +12.5 / -341 / -336 / -89 % RMS, leaderboard/sim2real.md)."""
    from bench.evaluate import evaluate

    opts = {"effort_weight": 1e-5}
    own = evaluate("lqg", plant="ode", scenario="tones:55", seconds=4.0, warmup=2.0, model="ode", options=opts)
    rig = evaluate("lqg", plant="rig", scenario="tones:55", seconds=4.0, warmup=2.0, model="ode", options=opts)
    own_rms = np.array(own.results[0]["rms"]["reduction_pct"])
    rig_rms = np.array(rig.results[0]["rms"]["reduction_pct"])
    assert (own_rms > 80).all(), own_rms
    assert (rig_rms[1:3] < -100).all() and rig_rms.mean() < 0, rig_rms
