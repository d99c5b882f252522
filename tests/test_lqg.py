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
    # and it solves the filter Riccati equation exactly
    p = scipy.linalg.solve_discrete_are(a.T, lqg.c.T, kf.Q, kf.R)
    l_are = a @ p @ lqg.c.T @ np.linalg.inv(lqg.c @ p @ lqg.c.T + kf.R)
    np.testing.assert_allclose(lqg.l, l_are, rtol=1e-8, atol=1e-12)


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


def test_lqr_on_its_plant_reduces_a_tonal_disturbance(lqr):
    from bench.evaluate import run_loop

    t = np.arange(4000) / 1000.0
    x0 = (0.3 * np.sin(2 * np.pi * 55 * t))[None]
    plant = FIRPlant(SMALL)
    unc = run_loop(plant, None, x0)
    ctl = run_loop(plant, lqr, x0)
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


def test_observer_form_reproduces_the_controller_with_clipped_drives(lqg):
    """The small exported form (exciter states filtered, drive history exact) equals ``step``
    sample by sample, also while the drives sit on the +-2 V limit."""
    a, b, c, d, f, bf, df = lqg.observer_form()
    assert a.shape[0] == 5 + len(lqg.ar) < lqg.a.shape[0]
    assert np.max(np.abs(np.linalg.eigvals(a))) < 1.0            # the estimator is stable
    lqg.reset(1)
    rng = np.random.default_rng(8)
    x = np.zeros(a.shape[0])
    s_hist = np.zeros((f.shape[2], 4))                            # s(n-1-k), newest first
    clipped = 0
    for _ in range(400):
        y = 0.5 * rng.standard_normal(4)
        g = np.einsum("iak,ka->i", f, s_hist)
        u_form = c @ x + d @ y + df @ g
        x = a @ x + b @ y + bf @ g
        u = lqg.step(y[None])[0]
        np.testing.assert_allclose(u, u_form, rtol=0, atol=1e-8 * max(1.0, np.abs(u).max()))
        s_hist = np.roll(s_hist, 1, axis=0)
        s_hist[0] = np.clip(u, -2.0, 2.0)
        clipped += np.any(np.abs(u) > 2.0)
    assert clipped > 10                                           # the clipped regime was exercised
