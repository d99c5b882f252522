"""``bound``: the optimal causal linear feed-forward controller for the plant and scenario it runs on.

An oracle and a reference row, not a rival: it is built from the *true* plant (``ctx.plant``) and
the scenario's exciter (``ctx.scenario``, seed ``ctx.seed``). The multichannel causal Wiener
problem is solved by least squares on a design record of that exciter:

    minimise  sum_n || d(n) + sum_a sum_k w[k, a] r_a(n - k) ||^2,

d the sensors with the exciter alone, r_a the sensors with actuator a driven by x0 alone (exact
plant responses, no truncated impulse response), u_a(n) = sum_k w[k, a] x0(n - k). With the
reference x0(n) known at the instant it acts, this is the floor that no linear causal controller
with that information (sensors y(n-1) and x0 up to n are functions of x0 for a linear plant) can
beat in mean square, up to the filter length ``taps`` and the design record.

On a nonlinear plant (``rig``) the responses are the rig's own (superposition of its responses
at the scenario's amplitude, a best linear model), and ``info()`` says so.

Actuator limit. Where cancelling the tones would need drives beyond +-2 V (weak members of the
perturbed family), the unconstrained solution would be clipped in the loop and fail badly. The bound then
raises the ridge (an effort penalty) by bisection on its logarithm until the design record's peak drive
is ``drive_margin`` x 2 V. The result is the least-squares optimum of that effort-penalised family: the
best this controller class can do within the limit. It is not a proven floor under a peak constraint,
and ``info()["limited_rows"]`` says which rows needed it.

Options: ``taps`` (64), ``design_seconds`` (20 s), ``ridge`` (1e-9, relative), ``drive_margin`` (0.95).
"""
from __future__ import annotations

import numpy as np

from agents.base import DRIVE_LIMIT_V, Controller, DesignContext
from agents.fxlms import fir_reference_state_space
from agents.linear_models import History, parse_options, plant_responses, require, wiener_normal_equations, wiener_solve

BOUND_DEFAULTS = {"taps": 64, "design_seconds": 20.0, "ridge": 1e-9, "drive_margin": 0.95}


def _peak_drive(w: np.ndarray, x0: np.ndarray, start: int) -> float:
    """max |u| over the design record (after ``start``) of u_a = w[:, a] * x0; w (taps, 4), x0 (T,)."""
    from scipy.signal import lfilter

    return float(max(np.abs(lfilter(w[:, a], [1.0], x0)[start:]).max() for a in range(w.shape[1])))


def limited_wiener(d, resp, x0, taps: int, start: int, ridge: float, limit_v: float):
    """Wiener filters (taps, 4) whose design peak drive is at most ``limit_v``: the given ridge if that
    suffices, else the smallest ridge (bisection on log10, 40 steps) that does. Returns (w, ms, ridge)."""
    eqs = wiener_normal_equations(d[..., None], resp, taps, start)
    w, ms = wiener_solve(*eqs, ridge)
    w = w.reshape(taps, 4)
    if _peak_drive(w, x0[0], start) <= limit_v:
        return w, float(ms[0]), ridge
    lo, hi = np.log10(max(ridge, 1e-12)), 6.0
    best = None
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        wm, msm = wiener_solve(*eqs, 10.0 ** mid)
        wm = wm.reshape(taps, 4)
        if _peak_drive(wm, x0[0], start) <= limit_v:
            hi, best = mid, (wm, float(msm[0]), 10.0 ** mid)
        else:
            lo = mid
    require(best is not None, "bound: no ridge keeps the design drives within the limit")
    return best


class Bound(Controller):
    """Fixed Wiener feed-forward filters (taps, 4) per batch row, from the true plant."""

    name = "bound"
    uses_reference = True

    def __init__(self, ctx: DesignContext | None = None):
        from plants.fir import FIRPlant
        from plants.registry import make_plant
        from plants.scenarios import make_scenario

        ctx = ctx or DesignContext()
        opts = parse_options(self.name, ctx.options, BOUND_DEFAULTS)
        require(opts["taps"] >= 1, f"bound: option taps must be >= 1, got {opts['taps']}")
        require(opts["design_seconds"] > 0, "bound: option design_seconds must be > 0")
        require(opts["ridge"] >= 0, "bound: option ridge must be >= 0")
        require(0 < opts["drive_margin"] <= 1, "bound: option drive_margin must lie in (0, 1]")
        self.options = opts
        taps = opts["taps"]
        scen = make_scenario(ctx.scenario, ctx.fs_hz)
        n = int(round(opts["design_seconds"] * ctx.fs_hz))
        x0 = scen.drive(n, ctx.fs_hz, seed=ctx.seed, batch=1)
        plant = make_plant(ctx.plant, batch_size=ctx.batch_size, seed=ctx.seed)
        per_row = getattr(plant, "weights", None) is not None and plant.weights.ndim == 4
        self.linear_model = "exact (linear plant)" if plant.linear else \
            "superposition of the nonlinear plant's responses at the scenario amplitude (best linear model)"
        # skip the start-up transient: two FIR lengths, or one second for state-space plants
        start = min(n // 2, taps + (2 * plant.taps if hasattr(plant, "taps") else int(ctx.fs_hz)))
        filters, resid, self.limited_rows = [], [], []
        rows = range(plant.batch_size) if per_row else [0]
        limit_v = opts["drive_margin"] * DRIVE_LIMIT_V
        for r in rows:
            one = FIRPlant(plant.weights[r], batch_size=1) if per_row else make_plant(ctx.plant, 1, ctx.seed)
            # each member is designed on its own row's exciter realisation (evaluation row r: seed + r)
            x0_r = scen.drive(n, ctx.fs_hz, seed=ctx.seed + r, batch=1) if per_row else x0
            d, resp = plant_responses(one, x0_r)
            w, ms, used = limited_wiener(d, resp, x0_r, taps, start, opts["ridge"], limit_v)
            if used != opts["ridge"]:
                self.limited_rows.append(int(r))
            filters.append(w)
            resid.append(ms)
        self._w = np.stack(filters)                     # (R, taps, 4)
        self.design_residual_ms_v2 = [float(v) for v in resid]
        self.design_disturbance_ms_v2 = float(np.mean(d[:, start:] ** 2))
        self.taps = taps
        self.reset(ctx.batch_size)

    def reset(self, batch_size: int) -> None:
        self.batch_size = batch_size
        self.x_hist = History(batch_size, self.taps)
        w = self._w if self._w.shape[0] == batch_size else np.broadcast_to(self._w[:1], (batch_size,) + self._w.shape[1:])
        self.w = np.ascontiguousarray(w)

    def step(self, sensors_v, reference_v=None):
        require(reference_v is not None, "bound needs the exciter drive x0 as its reference")
        self.x_hist.push(np.asarray(reference_v, dtype=np.float64).reshape(-1))
        return (self.x_hist.window()[:, None, :] @ self.w)[:, 0, :]

    def info(self) -> dict:
        return {"design": "causal multichannel Wiener (least squares on the true plant)",
                "linear_model": self.linear_model, "taps": self.taps,
                "design_residual_ms_v2": self.design_residual_ms_v2[:8],
                "design_disturbance_ms_v2": self.design_disturbance_ms_v2,
                "limited_rows": self.limited_rows[:16]}

    def frozen_filters(self) -> np.ndarray:
        """(B, 4 actuators, taps): u_a(n) = sum_k f[a, k] x0(n - k)."""
        return np.transpose(self.w, (0, 2, 1)).copy()

    def frozen_state_space(self, row: int = 0):
        """(A, B, C, D): input [y(n-1) (4), x0(n)], output u(n) (4), state the x0 shift register."""
        return fir_reference_state_space(self.frozen_filters()[row])


