"""``fxlms``: multichannel filtered-x LMS, feed-forward (reference = the exciter drive x0).

Four adaptive FIR control filters map the reference to the four actuator drives,
u_a(n) = sum_k w[k, a] x0(n - k). The gradient of the instantaneous squared error
||e(n)||^2 = ||y(n)||^2 with respect to w[k, a] is 2 sum_j e_j(n) r_ja(n - k), where
r_ja = s^_ja * x0 is the reference *filtered by the secondary-path estimate* s^_ja
(actuator a -> sensor j, the identified taps of the design model; never the truth, never the
primary path). The loop gives the controller y(n-1) at sample n, so each step adapts with
e(n-1) and r(n-1 - k) before it computes u(n).

Normalised step (NFxLMS): mu_n = mu / (eps + ||R(n)||^2), R the window of filtered references;
leakage: w <- (1 - leakage) w - mu_n grad.
Divergence guard: a row whose coefficients leave +-``coef_limit`` (or turn non-finite) is zeroed
and frozen (no control, no adaptation) and reported in ``info()["diverged"]``; the output is
never NaN.

The engine ``FxLMSCore`` is shared with ``fxlms-fb`` (agents/fxlms_fb.py), which feeds it a
four-channel reference synthesised from the sensors.
"""
from __future__ import annotations

import numpy as np

from agents.base import N_ACTUATORS, N_SENSORS, Controller, DesignContext
from agents.linear_models import (History, check_secondary, compose_paths, design_band_inverse, design_weights,
                                  parse_options, require)


class FxLMSCore:
    """Batched multichannel FxLMS engine: ``n_ref`` reference channels -> 4 drives, 4 error sensors.

    s_hat: secondary-path estimate (4 sensors, 4 actuators, N). Control filters W (B, taps*n_ref, 4)
    with row index k*n_ref + i (lag k, reference channel i). Per step: ``adapt(e)`` with the error
    matching the newest filtered reference, then ``push_reference(v)``, then ``output()``.
    The divergence guard checks the coefficients every ``CHECK_EVERY`` steps and the error every
    step; ``output()`` never returns NaN."""

    CHECK_EVERY = 8
    RESUM_EVERY = 1024  # exact recomputation of the running filtered-reference power

    def __init__(self, s_hat: np.ndarray, n_ref: int, taps: int, mu: float, leakage: float,
                 normalised: bool, eps: float, coef_limit: float, batch_size: int,
                 error_limit_v: float = 20.0, pre: np.ndarray | None = None, drive_guard_v: float = 10.0):
        self.s_hat = check_secondary(s_hat)
        # optional fixed pre-filter T (4a, 4c, NT): u = T * u', the adaptive part sees s_hat * T
        self.pre = None if pre is None else np.asarray(pre, dtype=np.float64)
        path = self.s_hat if self.pre is None else compose_paths(self.s_hat, self.pre)
        self.path = path
        self.n_sec = path.shape[2]
        self.n_ref, self.taps = int(n_ref), int(taps)
        self.mu, self.leakage, self.normalised = float(mu), float(leakage), bool(normalised)
        self.eps, self.coef_limit, self.error_limit_v = float(eps), float(coef_limit), float(error_limit_v)
        self.drive_guard_v = float(drive_guard_v)
        # s_flat[m, j*4 + a] = s_hat[j, a, m]  ->  r[i, (j, a)] = sum_m v[m, i] s_flat[m, (j, a)]
        self._s_flat = np.ascontiguousarray(np.transpose(path, (2, 0, 1)).reshape(self.n_sec, -1))
        if self.pre is not None:
            # t_flat[(k, c), a] = T[a, c, k]
            self._t_flat = np.ascontiguousarray(np.transpose(self.pre, (2, 1, 0)).reshape(-1, N_ACTUATORS))
        self.adapting = True
        self.w_frozen = None   # (B or 1, taps*n_ref, 4): filters that reset() restores while frozen
        # adapt only once the filtered-reference window is full (an NLMS step on a half-empty
        # window is huge and makes the filters jump)
        self.warm_steps = self.taps + self.n_sec
        self.reset(batch_size)

    def reset(self, batch_size: int) -> None:
        self.batch_size = b = int(batch_size)
        self.w = np.zeros((b, self.taps * self.n_ref, N_ACTUATORS))
        if self.w_frozen is not None:
            require(self.w_frozen.shape[0] in (1, b),
                    f"frozen filters of {self.w_frozen.shape[0]} rows cannot serve a batch of {b}")
            self.w[:] = self.w_frozen
        # references channel-first, (B, n_ref, time): the filtered-reference product reads the window
        # as a (B * n_ref, N) matrix without a copy
        self.v_hist = History(b, max(self.taps, self.n_sec), (), lead_shape=(self.n_ref,))
        # filtered references, sensor axis first: (B, 4 sensors, taps, n_ref, 4 actuators)
        self.r_hist = History(b, self.taps, (self.n_ref, N_ACTUATORS), lead_shape=(N_SENSORS,))
        self.power = np.zeros(b)
        if self.pre is not None:
            self.u_pre = History(b, self.pre.shape[2], (N_ACTUATORS,))
        self.diverged = np.zeros(b, bool)
        self.any_diverged = False
        self.steps = 0
        self.max_abs_coef = 0.0

    def freeze(self, frozen: bool = True) -> None:
        """Stop adapting and keep the current filters across ``reset`` (frozen) or resume adapting
        (and let ``reset`` start from zero filters again)."""
        self.adapting = not frozen
        self.w_frozen = self.w.copy() if frozen else None

    def adapt(self, e: np.ndarray) -> None:
        """One gradient step with the error e (B, 4) V of the sample the newest filtered reference
        belongs to."""
        if not self.adapting or self.steps < self.warm_steps:
            return
        b = self.batch_size
        if not np.abs(e).max() <= self.error_limit_v:                     # one reduction when all is well
            self._mark(~(np.abs(e).max(axis=1) <= self.error_limit_v))
        if self.any_diverged:
            e = np.where(self.diverged[:, None], 0.0, e)
        rwin = self.r_hist.window().reshape(b, N_SENSORS, -1)              # (B, 4j, taps*n_ref*4a)
        grad = (e[:, None, :] @ rwin).reshape(self.w.shape)
        if self.normalised:
            step = self.mu / (self.eps + self.power)
        else:
            step = self.mu
        if self.leakage:
            self.w *= 1.0 - self.leakage
        self.w -= (step[:, None, None] if self.normalised else step) * grad
        if self.steps % self.CHECK_EVERY == 0:
            self.check()

    def check(self) -> None:
        """The coefficient guard: rows beyond ``coef_limit`` (or non-finite) are zeroed and frozen."""
        peak = np.max(np.abs(self.w), axis=(1, 2))
        bad = ~(peak <= self.coef_limit)                                    # catches NaN too
        if bad.any():
            self._mark(bad)
            peak = np.where(bad, 0.0, peak)
        self.max_abs_coef = max(self.max_abs_coef, float(np.max(peak)))

    def _mark(self, rows: np.ndarray) -> None:
        self.diverged |= rows
        self.any_diverged = bool(self.diverged.any())
        self.w[rows] = 0.0

    def push_reference(self, v: np.ndarray) -> None:
        """Append the reference sample v(n) (B, n_ref) and its filtered version r(n)."""
        b = self.batch_size
        self.v_hist.push(v)
        vwin = self.v_hist.window()[:, :, :self.n_sec]                      # (B, n_ref, N)
        r = vwin.reshape(b * self.n_ref, self.n_sec) @ self._s_flat
        r = r.reshape(b, self.n_ref, N_SENSORS, N_ACTUATORS).swapaxes(1, 2)   # (B, 4j, n_ref, 4a)
        old = self.r_hist.oldest()
        self.power += np.einsum("bjia,bjia->b", r, r) - np.einsum("bjia,bjia->b", old, old)
        self.r_hist.push(r)
        self.steps += 1
        if self.steps % self.RESUM_EVERY == 0:
            rw = self.r_hist.window().reshape(b, -1)
            self.power = np.einsum("bi,bi->b", rw, rw)

    def output(self) -> np.ndarray:
        """u(n) (B, 4) V from the reference window (0 on rows that diverged)."""
        x = self.v_hist.window()[:, :, :self.taps]                           # (B, n_ref, taps)
        x = (x if self.n_ref == 1 else np.swapaxes(x, 1, 2)).reshape(self.batch_size, 1, -1)   # (k, i) order
        u = (x @ self.w)[:, 0, :]
        if self.pre is not None:
            self.u_pre.push(u)
            u = self.u_pre.window().reshape(self.batch_size, -1) @ self._t_flat
        if not np.abs(u).max() <= self.drive_guard_v:                     # NaN counts as bad
            bad = ~(np.abs(u).max(axis=1) <= self.drive_guard_v)
            self._mark(bad)
            u = np.where(bad[:, None], 0.0, u)
        return u

    def filters(self) -> np.ndarray:
        """The control filters (B, taps, n_ref, 4 actuators): u_a(n) = sum_k sum_i f[k, i, a] v_i(n-k)."""
        return self.w.reshape(self.batch_size, self.taps, self.n_ref, N_ACTUATORS).copy()


FXLMS_DEFAULTS = {
    "mu": 0.005,          # step size (normalised: relative to the filtered-reference power)
    "taps": 32,           # control filter length per actuator, samples
    "leakage": 0.0,       # coefficient leak per sample (0: none)
    "normalised": True,   # NFxLMS (True) or plain FxLMS with a fixed step mu (False)
    "eps": 1e-6,          # regularisation of the normalisation, V^2
    "coef_limit": 1e3,    # divergence guard: |w| beyond this (V/V) marks the row diverged
    "error_limit_v": 20.0,  # divergence guard: a sensor beyond this (V) marks the row diverged
    "drive_guard_v": 10.0,  # divergence guard: a requested drive beyond this (V; limit 2 V) marks it too
    "precondition": False,  # pre-filter the drives by a band inverse T of the secondary paths
    "precond_taps": 48,     # length of T, samples
    "precond_delay": 10,    # modelling delay of the inverse (s_hat * T ~ z^-delay I), samples
    "precond_ridge": 1e-4,  # regularisation of T (relative)
}


def _core_from_ctx(name: str, ctx: DesignContext, defaults: dict, secondary_path, n_ref: int):
    opts = parse_options(name, ctx.options, defaults)
    require(opts["taps"] >= 1, f"{name}: option taps must be >= 1, got {opts['taps']}")
    require(opts["mu"] > 0, f"{name}: option mu must be > 0, got {opts['mu']}")
    require(0 <= opts["leakage"] < 1, f"{name}: option leakage must lie in [0, 1), got {opts['leakage']}")
    require(opts["eps"] >= 0, f"{name}: option eps must be >= 0")
    require(opts["coef_limit"] > 0, f"{name}: option coef_limit must be > 0")
    if secondary_path is None:
        s_hat = design_weights(ctx.model)[:, 1:, :]
    else:
        s_hat = check_secondary(secondary_path)
    require(opts["error_limit_v"] > 0 and opts["drive_guard_v"] > 0,
            f"{name}: options error_limit_v and drive_guard_v must be > 0")
    require(opts["precond_taps"] >= 1 and opts["precond_delay"] >= 0 and opts["precond_ridge"] > 0,
            f"{name}: options precond_taps >= 1, precond_delay >= 0, precond_ridge > 0 required")
    pre = None
    if opts["precondition"]:
        pre = design_band_inverse(s_hat, opts["precond_taps"], opts["precond_delay"], fs_hz=ctx.fs_hz,
                                  ridge=opts["precond_ridge"])
    core = FxLMSCore(s_hat, n_ref, opts["taps"], opts["mu"], opts["leakage"], opts["normalised"],
                     opts["eps"], opts["coef_limit"], ctx.batch_size, opts["error_limit_v"], pre,
                     opts["drive_guard_v"])
    return opts, core


class FxLMS(Controller):
    """Feed-forward multichannel (N)FxLMS on the exciter drive x0.

    Given: ``ctx.model``'s secondary paths x1..x4 -> d1..d4 only (or ``secondary_path``
    (4, 4, N) passed explicitly, e.g. in tests). Options (``ctx.options``): ``mu`` (0.005),
    ``taps`` (32), ``leakage`` (0), ``normalised`` (True), ``eps`` (1e-6 V^2), ``coef_limit`` (1e3 V/V),
    ``error_limit_v`` (20 V: a sensor beyond it while adapting marks the row diverged),
    ``drive_guard_v`` (10 V: a requested drive beyond it marks the row diverged), ``precondition``
    (False: pre-filter the drives by a regularised band inverse T of the secondary paths, options
    ``precond_taps`` 48, ``precond_delay`` 10, ``precond_ridge`` 1e-4).
    ``info()``: {"diverged": bool, "diverged_rows": int, "adapting": bool, "max_abs_coef": float}.
    """

    name = "fxlms"
    uses_reference = True

    def __init__(self, ctx: DesignContext | None = None, secondary_path=None):
        ctx = ctx or DesignContext()
        self.options, self.core = _core_from_ctx(self.name, ctx, FXLMS_DEFAULTS, secondary_path, n_ref=1)

    def reset(self, batch_size: int) -> None:
        self.core.reset(batch_size)

    def freeze(self, frozen: bool = True) -> None:
        """Stop (or resume) adapting; the filters then act as a fixed linear controller and
        ``reset`` keeps them (it clears the signal histories only)."""
        self.core.freeze(frozen)

    def step(self, sensors_v, reference_v=None):
        require(reference_v is not None, f"{self.name} needs the exciter drive x0 as its reference")
        self.core.adapt(np.asarray(sensors_v, dtype=np.float64))
        self.core.push_reference(np.asarray(reference_v, dtype=np.float64).reshape(-1, 1))
        return self.core.output()

    def info(self) -> dict:
        c = self.core
        return {"diverged": bool(c.diverged.any()), "diverged_rows": int(c.diverged.sum()),
                "adapting": bool(c.adapting), "max_abs_coef": float(c.max_abs_coef),
                "options": dict(self.options)}

    def frozen_filters(self) -> np.ndarray:
        """The current control filters (B, 4 actuators, taps): u_a(n) = sum_k f[a, k] x0(n - k)."""
        return np.transpose(self.core.filters()[:, :, 0, :], (0, 2, 1))

    def effective_filters(self, row: int = 0) -> np.ndarray:
        """The whole frozen controller of batch row ``row`` as FIR filters W (4 actuators, 1, L) on x0:
        u_a(n) = sum_k W[a, 0, k] x0(n - k), the pre-filter T (option ``precondition``) folded in
        (L = taps + NT - 1 then). The drives are the loop's to clip."""
        f = self.frozen_filters()[row][:, None, :]          # (4 c, 1, taps)
        return fold_prefilter(f, self.core.pre)

    def frozen_state_space(self, row: int = 0):
        """(A, B, C, D) of the frozen controller of batch row ``row``: input [y(n-1) (4), x0(n)] (5),
        output u(n) (4); state q(n) = [x0(n-1), ..., x0(n-L+1)] (a shift register)."""
        return fir_reference_state_space(self.effective_filters(row)[:, 0, :])


def fold_prefilter(f: np.ndarray, pre: np.ndarray | None) -> np.ndarray:
    """Filters f (4 c, n_src, L) followed by the fixed pre-filter T (4 a, 4 c, NT) as one bank
    (4 a, n_src, L + NT - 1): W[a, i] = sum_c T[a, c] * f[c, i] (convolution); f itself if T is None."""
    if pre is None:
        return np.ascontiguousarray(f)
    from scipy.signal import fftconvolve

    out = fftconvolve(pre[:, :, None, :], f[None, :, :, :], axes=3)   # (4a, 4c, n_src, L + NT - 1)
    return np.ascontiguousarray(out.sum(axis=1))


def fir_reference_state_space(f: np.ndarray):
    """State space of u_a(n) = sum_k f[a, k] x0(n-k) with input [y (4), x0]: (A, B, C, D)."""
    n_act, taps = f.shape
    n = max(taps - 1, 1)
    a = np.eye(n, k=-1)
    b = np.zeros((n, N_SENSORS + 1))
    b[0, N_SENSORS] = 1.0
    c = np.zeros((n_act, n))
    c[:, :taps - 1] = f[:, 1:]
    d = np.zeros((n_act, N_SENSORS + 1))
    d[:, N_SENSORS] = f[:, 0]
    return a, b, c, d
