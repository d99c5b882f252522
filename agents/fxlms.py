"""``fxlms``: multichannel filtered-x LMS, feed-forward (reference = the exciter drive x0).

Four adaptive FIR control filters map the reference to the four actuator drives,
u_a(n) = sum_k w[k, a] x0(n - k). The gradient of the instantaneous squared error
||e(n)||^2 = ||y(n)||^2 with respect to w[k, a] is 2 sum_j e_j(n) r_ja(n - k), where
r_ja = s^_ja * x0 is the reference *filtered by the secondary-path estimate* s^_ja
(actuator a -> sensor j, the identified taps of the design model; never the truth, never the
primary path). The loop gives the controller y(n-1) at sample n, so each step adapts with
e(n-1) and r(n-1 - k) before it computes u(n).

Normalised step (NFxLMS): mu_n = mu / (eps + ||R(n)||^2), R the window of filtered references;
leakage: w <- (1 - leakage) w - mu_n grad. Optional step-size schedule ("gear shifting"): with
``mu_decay_s`` > 0 the step falls from ``mu`` to ``mu_final`` as exp(-t / mu_decay_s) over the adapting
time t, a large step to converge and a small one to sit close to the optimum (see ``fxlms-fb``).
Divergence guard: a row whose coefficients leave +-``coef_limit`` (or turn non-finite) is zeroed
and frozen (no control, no adaptation) and reported in ``info()["diverged"]``; the output is
never NaN.

The engine ``FxLMSCore`` is shared with ``fxlms-fb`` (agents/fxlms_fb.py), which feeds it a
four-channel reference synthesised from the sensors.

Speed: one control sample of a batch is a handful of calls -- a numba "head" kernel (adaptation, the
new reference sample), one BLAS product for the filtered references of every row and reference channel
(float32: the largest cost of a step), and a numba "tail" kernel (ring buffers, normalisation power,
drives, guards) -- instead of a few dozen numpy operations. The kernels are serial and compiled without
fastmath, so a run repeats bit for bit and does not depend on the number of threads (checked with 1 and
2 BLAS / numba threads). Measured on the shared 2-core machine, old and new interleaved in one run
(B = 64, 30 s of fir/sim1, ``step()`` alone inside the loop, medians of 3): fxlms 4.9 s -> 2.5 s,
fxlms-fb 9.7 s -> 4.3 s.
"""
from __future__ import annotations

import numba
import numpy as np

from agents.base import N_ACTUATORS, N_SENSORS, Controller, DesignContext
from agents.linear_models import (check_secondary, compose_paths, design_band_inverse, design_weights,
                                  parse_options, require)


# -- the per-sample kernels (numba; serial, no fastmath: bit-deterministic, independent of thread count) --
# State lives in numpy arrays owned by FxLMSCore / FeedbackFxLMS. Ring buffers write each sample twice
# (at pos and pos + L), so the window buf[pos:pos + L] (index 0 the newest) is always contiguous.
# One sample = a "head" kernel (adapt with the error, store the new reference sample), one BLAS product
# for the filtered references of all rows (FxLMSCore._filter: the one O(B n_ref N 16) part), and the
# "tail" kernel (filtered-reference ring, its power, the drives, the guard). Per batch row the kernels
# do all of that row's work before the next row (its few kB of state stay in cache).
# ist (int64): [pos_v, pos_r, steps, adapting, normalised, warm_steps, check_every, resum_every,
#               any_diverged, pos_p]
# par (float64): [mu (the current step size), keep = 1 - leakage, eps, coef_limit, error_limit_v, drive_guard_v,
#                 max_abs_coef, mu_final, decay (per adapting sample: mu <- mu_final + decay (mu - mu_final))]
_POS_V, _POS_R, _STEPS, _ADAPTING, _NORMALISED, _WARM, _CHECK, _RESUM, _ANY_DIV, _POS_P = range(10)
_MU, _KEEP, _EPS, _COEF_LIM, _ERR_LIM, _DRIVE_GUARD, _MAX_COEF, _MU_FINAL, _DECAY = range(9)
_jit = numba.njit(cache=True, nogil=True)


@_jit
def _mark_row(w, diverged, ist, b):
    diverged[b] = True
    ist[_ANY_DIV] = 1
    w[b] = 0.0


@_jit
def _adapt_row(b, e, w, r_buf, power, diverged, ist, par, pr, check):
    """Row b: w <- keep w - step sum_j e_j R_j (R: the filtered-reference window at ring position pr);
    e (B, 4) V, w (B, taps * n_ref, 4), r_buf (B, 2 taps, 4, n_ref * 4)."""
    if diverged[b]:
        return
    for j in range(e.shape[1]):
        if not abs(e[b, j]) <= par[_ERR_LIM]:            # NaN counts as bad
            _mark_row(w, diverged, ist, b)
            return
    taps, nc = r_buf.shape[1] // 2, r_buf.shape[3]
    wb = w[b].reshape((taps, nc))
    step = par[_MU] / (par[_EPS] + power[b]) if ist[_NORMALISED] else par[_MU]
    keep = par[_KEEP]
    e0, e1, e2, e3 = e[b, 0], e[b, 1], e[b, 2], e[b, 3]
    for k in range(taps):
        r0, r1, r2, r3 = r_buf[b, pr + k, 0], r_buf[b, pr + k, 1], r_buf[b, pr + k, 2], r_buf[b, pr + k, 3]
        wk = wb[k]
        for c in range(nc):
            wk[c] = keep * wk[c] - step * (e0 * r0[c] + e1 * r1[c] + e2 * r2[c] + e3 * r3[c])
    if check:
        peak = 0.0
        for k in range(taps):
            for c in range(nc):
                a = abs(wb[k, c])
                if not a <= par[_COEF_LIM]:
                    _mark_row(w, diverged, ist, b)
                    return
                peak = max(peak, a)
        par[_MAX_COEF] = max(par[_MAX_COEF], peak)


@_jit
def _anneal(par):
    """One adapting sample of the step-size schedule: mu approaches mu_final geometrically."""
    par[_MU] = par[_MU_FINAL] + par[_DECAY] * (par[_MU] - par[_MU_FINAL])


@_jit
def _adapt(e, w, r_buf, power, diverged, ist, par):
    """Adapt every row with the error e (B, 4) V of the sample the newest filtered reference belongs to."""
    if ist[_ADAPTING] != 0 and ist[_STEPS] >= ist[_WARM]:
        check = ist[_STEPS] % ist[_CHECK] == 0
        for b in range(w.shape[0]):
            _adapt_row(b, e, w, r_buf, power, diverged, ist, par, ist[_POS_R], check)
        _anneal(par)


@_jit
def _advance(ist, v_buf, r_buf, u_pre):
    """Advance the ring positions of the reference, the filtered reference and the pre-filter by one sample."""
    ist[_POS_V] = (ist[_POS_V] - 1) % (v_buf.shape[2] // 2)
    ist[_POS_R] = (ist[_POS_R] - 1) % (r_buf.shape[1] // 2)
    if u_pre.shape[1]:
        ist[_POS_P] = (ist[_POS_P] - 1) % (u_pre.shape[1] // 2)
    ist[_STEPS] += 1


@_jit
def _store_v_row(b, v, v_buf, v_lo, pv):
    """Row b's reference sample into the ring v_buf and its float32 shadow v_lo (what the filtered-reference
    product reads: the same rounding it used to apply to a copy of the window)."""
    lv = v_buf.shape[2] // 2
    for i in range(v_buf.shape[1]):
        x = v[b, i]
        v_buf[b, i, pv] = x
        v_buf[b, i, pv + lv] = x
        v_lo[b, i, pv] = x
        v_lo[b, i, pv + lv] = x


@_jit
def _push_v(v, v_buf, v_lo, r_buf, u_pre, ist):
    """Store the reference sample v(n) (B, n_ref) of every row (the head without adaptation)."""
    _advance(ist, v_buf, r_buf, u_pre)
    for b in range(v.shape[0]):
        _store_v_row(b, v, v_buf, v_lo, ist[_POS_V])


@_jit
def _ff_head(e, v, w, v_buf, v_lo, r_buf, power, diverged, u_pre, ist, par):
    """Feed-forward head: adapt on e (B, 4), store v(n) (B, n_ref)."""
    adapt = ist[_ADAPTING] != 0 and ist[_STEPS] >= ist[_WARM]
    check = ist[_STEPS] % ist[_CHECK] == 0
    pr_old = ist[_POS_R]
    _advance(ist, v_buf, r_buf, u_pre)
    for b in range(w.shape[0]):
        if adapt:
            _adapt_row(b, e, w, r_buf, power, diverged, ist, par, pr_old, check)
        _store_v_row(b, v, v_buf, v_lo, ist[_POS_V])
    if adapt:
        _anneal(par)


@_jit
def _imc_head(y, su, mix, w, v_buf, v_lo, r_buf, power, diverged, u_pre, ist, par, d_hat, ref):
    """Feedback (IMC) head: adapt on y (B, 4), d^ = y - su (su (B, 4): the model's actuator contribution),
    store the reference d^ @ mix (4, n_ref)."""
    adapt = ist[_ADAPTING] != 0 and ist[_STEPS] >= ist[_WARM]
    check = ist[_STEPS] % ist[_CHECK] == 0
    pr_old = ist[_POS_R]
    _advance(ist, v_buf, r_buf, u_pre)
    for b in range(y.shape[0]):
        if adapt:
            _adapt_row(b, y, w, r_buf, power, diverged, ist, par, pr_old, check)
        for j in range(y.shape[1]):
            d_hat[b, j] = y[b, j] - su[b, j]
        for i in range(mix.shape[1]):
            s = 0.0
            for j in range(mix.shape[0]):
                s += d_hat[b, j] * mix[j, i]
            ref[b, i] = s
        _store_v_row(b, ref, v_buf, v_lo, ist[_POS_V])
    if adapt:
        _anneal(par)


@_jit
def _tail(r_new, w, v_buf, r_buf, power, diverged, u, ist, par, t_coef, u_pre, u_buf, pos_u, limit_v):
    """Store the filtered references r_new (B n_ref, 4j * 4a) rows (b, i) and compute the drives u(n) (B, 4):
    u'(n)[a] = sum_k sum_i w[k n_ref + i, a] v_i(n - k); with a pre-filter T (t_coef (NT, 4c, 4a), ring
    u_pre (B, 2 NT, 4)) u(n)[a] = sum_k sum_c T[a, c, k] u'_c(n - k), else u = u'. A row whose u leaves
    +-drive_guard_v (or is NaN) is marked diverged and outputs 0. With a drive ring u_buf (B, 2N, 4)
    (feedback), the applied drive clip(u, +-limit_v) is appended; returns its new position."""
    nb, n_ref, n_act = w.shape[0], v_buf.shape[1], w.shape[2]
    taps, n_j, nc = r_buf.shape[1] // 2, r_buf.shape[2], r_buf.shape[3]
    pv, pr, pp = ist[_POS_V], ist[_POS_R], ist[_POS_P]
    resum = ist[_STEPS] % ist[_RESUM] == 0
    nt = t_coef.shape[0]
    n_u = u_buf.shape[1] // 2
    p_u = (pos_u - 1) % n_u if n_u else 0
    for b in range(nb):
        # the filtered-reference ring and its running power
        old = 0.0
        for j in range(n_j):
            for c in range(nc):
                x = r_buf[b, pr, j, c]
                old += x * x
        new = 0.0
        for i in range(n_ref):
            rr = r_new[b * n_ref + i]
            for j in range(n_j):
                for a in range(n_act):
                    x = rr[j * n_act + a]
                    r_buf[b, pr, j, i * n_act + a] = x
                    r_buf[b, pr + taps, j, i * n_act + a] = x
                    new += x * x
        if resum:                                    # exact recomputation against round-off drift
            p = 0.0
            for k in range(taps):
                for j in range(n_j):
                    for c in range(nc):
                        x = r_buf[b, pr + k, j, c]
                        p += x * x
            power[b] = p
        else:
            power[b] += new - old
        # the drives
        u0 = u1 = u2 = u3 = 0.0
        wb = w[b]
        for k in range(taps):
            for i in range(n_ref):
                x = v_buf[b, i, pv + k]
                wr = wb[k * n_ref + i]
                u0 += x * wr[0]
                u1 += x * wr[1]
                u2 += x * wr[2]
                u3 += x * wr[3]
        if nt:
            u_pre[b, pp, 0] = u_pre[b, pp + nt, 0] = u0
            u_pre[b, pp, 1] = u_pre[b, pp + nt, 1] = u1
            u_pre[b, pp, 2] = u_pre[b, pp + nt, 2] = u2
            u_pre[b, pp, 3] = u_pre[b, pp + nt, 3] = u3
            u0 = u1 = u2 = u3 = 0.0
            for k in range(nt):
                for c in range(n_act):
                    x = u_pre[b, pp + k, c]
                    tk = t_coef[k, c]
                    u0 += x * tk[0]
                    u1 += x * tk[1]
                    u2 += x * tk[2]
                    u3 += x * tk[3]
        g = par[_DRIVE_GUARD]
        if not (abs(u0) <= g and abs(u1) <= g and abs(u2) <= g and abs(u3) <= g):
            _mark_row(w, diverged, ist, b)
            u0 = u1 = u2 = u3 = 0.0
            if nt:                                   # the frozen row's pre-filter history restarts from 0
                u_pre[b] = 0.0
        u[b, 0], u[b, 1], u[b, 2], u[b, 3] = u0, u1, u2, u3
        if n_u:
            for a in range(n_act):
                x = min(max(u[b, a], -limit_v), limit_v)
                u_buf[b, p_u, a] = x
                u_buf[b, p_u + n_u, a] = x
    return p_u


@_jit
def _imc_push(u, u_buf, pos_u, limit_v):
    """Append the applied drive clip(u(n), +-limit_v) (B, 4) to the ring u_buf (B, 2N, 4); returns its new
    position."""
    n = u_buf.shape[1] // 2
    p = (pos_u - 1) % n
    for b in range(u.shape[0]):
        for a in range(u_buf.shape[2]):
            x = min(max(u[b, a], -limit_v), limit_v)
            u_buf[b, p, a] = x
            u_buf[b, p + n, a] = x
    return p


class FxLMSCore:
    """Batched multichannel FxLMS engine: ``n_ref`` reference channels -> 4 drives, 4 error sensors.

    s_hat: secondary-path estimate (4 sensors, 4 actuators, N). Control filters W (B, taps*n_ref, 4)
    with row index k*n_ref + i (lag k, reference channel i). Per step: ``adapt(e)`` with the error
    matching the newest filtered reference, then ``push_reference(v)``, then ``output()`` -- or all
    three in one kernel call, ``step(e, v)``. The divergence guard checks the coefficients every
    ``CHECK_EVERY`` steps and the error every step; ``output()`` never returns NaN.

    The per-sample work is done by the numba kernels above on state arrays owned here: ``w``
    (B, taps*n_ref, 4), the reference ring ``v_buf`` (B, n_ref, 2 Lv), the filtered-reference ring
    ``r_buf`` (B, 2 taps, 4 sensors, n_ref * 4 actuators) and its running power ``power`` (B,) V^2.
    The step options (mu, leakage, ...) are fixed at construction."""

    CHECK_EVERY = 8
    RESUM_EVERY = 1024  # exact recomputation of the running filtered-reference power
    FILTER_DTYPE = np.float32  # precision of the filtered-reference product (see _filter)

    def __init__(self, s_hat: np.ndarray, n_ref: int, taps: int, mu: float, leakage: float,
                 normalised: bool, eps: float, coef_limit: float, batch_size: int,
                 error_limit_v: float = 20.0, pre: np.ndarray | None = None, drive_guard_v: float = 10.0,
                 mu_final: float | None = None, mu_decay_samples: float = 0.0):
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
        # path_flat[m, j*4 + a] = path[j, a, m]  ->  r[j, i, a] = sum_m v_i(n - m) path_flat[m, (j, a)]
        self._path_flat = np.ascontiguousarray(np.transpose(path, (2, 0, 1)).reshape(self.n_sec, -1))
        # t_coef[k, c, a] = T[a, c, k] (no pre-filter: zero taps, which the kernels skip)
        self._t_coef = (np.zeros((0, N_ACTUATORS, N_ACTUATORS)) if self.pre is None
                        else np.ascontiguousarray(np.transpose(self.pre, (2, 1, 0))))
        self._path_lo = self._path_flat.astype(self.FILTER_DTYPE)
        self._lv = max(self.taps, self.n_sec)
        # adapt only once the filtered-reference window is full (an NLMS step on a half-empty
        # window is huge and makes the filters jump)
        self.warm_steps = self.taps + self.n_sec
        self._ist = np.zeros(10, np.int64)
        self._ist[[_ADAPTING, _NORMALISED, _WARM, _CHECK, _RESUM]] = (
            1, int(self.normalised), self.warm_steps, self.CHECK_EVERY, self.RESUM_EVERY)
        # step-size schedule: mu(n) = mu_final + (mu - mu_final) exp(-n / mu_decay_samples) over the adapting
        # samples n since reset (mu_decay_samples 0: the constant step mu)
        self.mu_final = self.mu if mu_final is None or not mu_decay_samples > 0 else float(mu_final)
        self.mu_decay_samples = float(mu_decay_samples) if mu_decay_samples > 0 else 0.0
        decay = float(np.exp(-1.0 / self.mu_decay_samples)) if self.mu_decay_samples else 1.0
        self._par = np.zeros(9)
        self._par[[_MU, _KEEP, _EPS, _COEF_LIM, _ERR_LIM, _DRIVE_GUARD, _MU_FINAL, _DECAY]] = (
            self.mu, 1.0 - self.leakage, self.eps, self.coef_limit, self.error_limit_v, self.drive_guard_v,
            self.mu_final, decay)
        self.w_frozen = None   # (B or 1, taps*n_ref, 4): filters that reset() restores while frozen
        self.reset(batch_size)

    # the kernels' integer / float state, as attributes
    steps = property(lambda self: int(self._ist[_STEPS]),
                     lambda self, n: self._ist.__setitem__(_STEPS, int(n)), doc="samples pushed since reset")
    adapting = property(lambda self: bool(self._ist[_ADAPTING]),
                        lambda self, on: self._ist.__setitem__(_ADAPTING, int(bool(on))))
    any_diverged = property(lambda self: bool(self._ist[_ANY_DIV]))
    mu_now = property(lambda self: float(self._par[_MU]), doc="the current step size of the schedule")
    reference_length = property(lambda self: self._lv, doc="samples of reference history the engine keeps")
    max_abs_coef = property(lambda self: float(self._par[_MAX_COEF]),
                            doc="largest |w| seen by the coefficient guard (V/V)")

    def reset(self, batch_size: int) -> None:
        self.batch_size = b = int(batch_size)
        self.w = np.zeros((b, self.taps * self.n_ref, N_ACTUATORS))
        if self.w_frozen is not None:
            require(self.w_frozen.shape[0] in (1, b),
                    f"frozen filters of {self.w_frozen.shape[0]} rows cannot serve a batch of {b}")
            self.w[:] = self.w_frozen
        self.v_buf = np.zeros((b, self.n_ref, 2 * self._lv))
        self.v_lo = np.zeros((b, self.n_ref, 2 * self._lv), self.FILTER_DTYPE)   # its float32 shadow
        self.r_buf = np.zeros((b, 2 * self.taps, N_SENSORS, self.n_ref * N_ACTUATORS))
        self.power = np.zeros(b)
        self.u_pre = np.zeros((b, 2 * self._t_coef.shape[0], N_ACTUATORS))   # u' ring of the pre-filter
        self.diverged = np.zeros(b, bool)
        self._u = np.zeros((b, N_ACTUATORS))
        self._r_new = np.empty((b * self.n_ref, N_SENSORS * N_ACTUATORS), self.FILTER_DTYPE)  # newest r(n)
        self._no_ring = np.zeros((b, 0, N_ACTUATORS))                       # "no drive ring" for _tail
        self._path_lo = self._path_flat.astype(self.FILTER_DTYPE)          # the shared estimate again
        self._ist[[_POS_V, _POS_R, _STEPS, _ANY_DIV, _POS_P]] = 0
        self._par[_MAX_COEF] = 0.0
        self._par[_MU] = self.mu                 # the step-size schedule starts again

    def freeze(self, frozen: bool = True) -> None:
        """Stop adapting and keep the current filters across ``reset`` (frozen) or resume adapting
        (and let ``reset`` start from zero filters again)."""
        self.adapting = not frozen
        self.w_frozen = self.w.copy() if frozen else None

    def adapt(self, e: np.ndarray) -> None:
        """One gradient step with the error e (B, 4) V of the sample the newest filtered reference
        belongs to (rows whose error leaves +-error_limit_v are marked diverged)."""
        _adapt(_f64(e), self.w, self.r_buf, self.power, self.diverged, self._ist, self._par)

    def set_paths(self, paths: np.ndarray) -> None:
        """Give every batch row its own secondary-path estimate, paths (B, 4 sensors, 4 actuators, N) V/V
        (N as ``s_hat``'s; no pre-filter), e.g. identified online (``agents.fxlms_id``). ``reset`` returns
        to the shared ``s_hat``."""
        p = np.asarray(paths, dtype=np.float64)
        require(self.pre is None, "per-row secondary paths cannot be combined with a pre-filter")
        require(p.shape == (self.batch_size, N_SENSORS, N_ACTUATORS, self.n_sec) and np.isfinite(p).all(),
                f"per-row secondary paths must be finite, of shape {(self.batch_size, N_SENSORS, N_ACTUATORS, self.n_sec)}, "
                f"got {p.shape}")
        self._path_lo = np.ascontiguousarray(np.transpose(p, (0, 3, 1, 2)).reshape(self.batch_size, self.n_sec, -1),
                                             dtype=self.FILTER_DTYPE)                   # (B, N, 4j * 4a)

    def _filter(self) -> None:
        """r(n) of every row and reference channel in one BLAS product: (B n_ref, N) @ (N, 4j * 4a) (per-row
        paths: B products (n_ref, N) @ (N, 4j * 4a)), in float32 (FILTER_DTYPE): the filtered reference only
        sets the gradient's direction, where 1e-7 relative round-off is far below the LMS gradient noise, and
        sgemm takes half the time of dgemm (the largest cost of a step). The filters, the drives and the IMC
        model stay float64."""
        pv = int(self._ist[_POS_V])
        b = self.batch_size
        if self._path_lo.ndim == 2:   # the window of the shadow ring, a strided view BLAS reads in place
            np.matmul(self.v_lo.reshape(b * self.n_ref, -1)[:, pv:pv + self.n_sec], self._path_lo, out=self._r_new)
        else:
            np.matmul(self.v_lo[:, :, pv:pv + self.n_sec], self._path_lo, out=self._r_new.reshape(b, self.n_ref, -1))

    def _finish(self, u_buf: np.ndarray, pos_u: int, limit_v: float) -> int:
        """The tail kernel: filtered-reference ring, drives into ``self._u``; returns the drive-ring position."""
        self._u = np.empty((self.batch_size, N_ACTUATORS))
        return _tail(self._r_new, self.w, self.v_buf, self.r_buf, self.power, self.diverged, self._u, self._ist,
                     self._par, self._t_coef, self.u_pre, u_buf, pos_u, limit_v)

    def push_reference(self, v: np.ndarray) -> np.ndarray:
        """Append the reference sample v(n) (B, n_ref) and its filtered version r(n); returns
        u(n) (B, 4) V, as ``output()`` does."""
        _push_v(_f64(v), self.v_buf, self.v_lo, self.r_buf, self.u_pre, self._ist)
        self._filter()
        self._finish(self._no_ring, 0, 0.0)
        return self._u

    def output(self) -> np.ndarray:
        """u(n) (B, 4) V for the newest reference sample (0 on rows that diverged; computed by
        ``push_reference``)."""
        return self._u

    def step(self, e: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``adapt(e)``, ``push_reference(v)``, ``output()`` fused: u(n) (B, 4) V."""
        _ff_head(_f64(e), _f64(v), self.w, self.v_buf, self.v_lo, self.r_buf, self.power, self.diverged, self.u_pre,
                 self._ist, self._par)
        self._filter()
        self._finish(self._no_ring, 0, 0.0)
        return self._u

    def filters(self) -> np.ndarray:
        """The control filters (B, taps, n_ref, 4 actuators): u_a(n) = sum_k sum_i f[k, i, a] v_i(n-k)."""
        return self.w.reshape(self.batch_size, self.taps, self.n_ref, N_ACTUATORS).copy()


def _f64(a) -> np.ndarray:
    """A C-contiguous float64 array (no copy when it is one already): what the kernels are compiled for."""
    return np.ascontiguousarray(a, dtype=np.float64)


FXLMS_DEFAULTS = {
    "mu": 0.005,          # step size (normalised: relative to the filtered-reference power)
    "taps": 32,           # control filter length per actuator, samples
    "leakage": 0.0,       # coefficient leak per sample (0: none)
    "normalised": True,   # NFxLMS (True) or plain FxLMS with a fixed step mu (False)
    "mu_final": 0.0,      # step-size schedule: mu decays to this ... (only with mu_decay_s > 0)
    "mu_decay_s": 0.0,    # ... with this time constant, s of adaptation (0: the constant step mu)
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
    require(opts["mu_final"] >= 0 and opts["mu_decay_s"] >= 0,
            f"{name}: options mu_final and mu_decay_s must be >= 0, got {opts['mu_final']}, {opts['mu_decay_s']}")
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
                     opts["drive_guard_v"], opts["mu_final"], opts["mu_decay_s"] * ctx.fs_hz)
    return opts, core


class FxLMS(Controller):
    """Feed-forward multichannel (N)FxLMS on the exciter drive x0.

    Given: ``ctx.model``'s secondary paths x1..x4 -> d1..d4 only (or ``secondary_path``
    (4, 4, N) passed explicitly, e.g. in tests). Options (``ctx.options``): ``mu`` (0.005),
    ``mu_final`` (0) and ``mu_decay_s`` (0 s: a constant step; > 0: mu falls to mu_final with that time
    constant of adaptation), ``taps`` (32), ``leakage`` (0), ``normalised`` (True), ``eps`` (1e-6 V^2), ``coef_limit`` (1e3 V/V),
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
        return self.core.step(sensors_v, np.asarray(reference_v, dtype=np.float64).reshape(-1, 1))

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
