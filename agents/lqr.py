"""``lqr`` (full plant state; simulation only) and ``lqg`` (sensors only), designed with python-control.

Model. The plant in standard form, state p(n) before sample n's drives v(n) = [x0(n), u(n)]:
    p(n+1) = Ap p + Bp v,   y(n) = Cp p + Dp v.
For an FIR plant (taps (4, 5, N)) the state is the input history, p(n) = [v(n-1), ..., v(n-N+1)]
(5(N-1) states; an exact realisation, sparse, no reduction needed); for a state-space plant
(``ode``: x(n+1) = A x + B v, y = C x(n+1) + D v) it is Ap = A, Bp = B, Cp = C A, Dp = C B + D.

Internal model of the 50-60 Hz disturbance: the exciter drive x0 is the output of an all-pole
resonator model, x0(n) = sum_i a_i x0(n-i) + w(n), with state h(n) = [x0(n), ..., x0(n-q+1)].
``disturbance="band"`` (default) takes the poles of the 4th-order Butterworth 50-60 Hz band-pass
(the noise scenario's generator and the RL training signal: 8 damped resonator poles across the
band); ``disturbance="scenario"`` puts resonators of radius ``resonator_radius`` at the scenario's
tones (band model for non-tonal scenarios). The design uses the model's modal (real block-diagonal)
coordinates m = T h (``ar_modal``: the companion form makes the Riccati solutions ill-conditioned).
The augmented state z = [p; m]:
    z(n+1) = A z + B u,  y = C z + D u,  A = [[Ap, Bp0 e0' T^-1], [0, Am]], B = [Bpu; 0],
    C = [Cp, Dp0 e0' T^-1], D = Dpu.

Design time. Both Riccati equations (LQR gain, Kalman gain) are solved by structure-preserving
doubling (``solve_dare_doubling``; python-control's ``dlqr``'s QZ solver as the fallback), and the
designs are cached in-process by the bytes of their matrices, so a suite that builds the same
controller for many scenarios designs once.

Weights: J = sum_n ||y(n)||^2 + ``effort_weight`` ||u(n)||^2 (V^2), i.e. Q = C'C, R = D'D +
effort_weight I, N = C'D (the ``control.dlqr`` problem with the cross term). The default effort_weight 0.1
keeps the drives inside the +-2 V limit on sim1 (clipping only in the start-up transient): with
1e-2 or less the gain chases the identified model's large out-of-band gains, the drives sit on
the limit and the loop is lost (measured on fir/sim1).

- ``LQR``: u(n) = -K z(n), z known exactly: the plant state is simulated inside the controller
  from the true plant (``ctx.plant``) and the drives it applies (clipped as the loop clips), and
  h(n) comes from the reference x0 (``uses_reference``). Plants whose state cannot be known (the
  noisy, nonlinear ``rig``) are refused.
- ``LQG``: the same gain on the state predicted by a steady-state Kalman filter (the ``control.dlqe`` problem)
  on the *design model* (``ctx.model``, FIR), driven by the four sensors only:
  z^(n) = A z^(n-1) + B u(n-1) + L (y(n-1) - C z^(n-1) - D u(n-1)), u(n) = -K z^(n).
  Process noise: w with variance that gives x0 the RMS ``disturbance_rms_v``; sensor noise
  ``sensor_noise_v`` (white, per sensor).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from agents.base import DRIVE_LIMIT_V, N_ACTUATORS, N_SENSORS, Controller, DesignContext
from agents.linear_models import History, design_weights, parse_options, require

LQ_DEFAULTS = {
    "effort_weight": 0.1,        # rho in J = sum ||y||^2 + rho ||u||^2
    "disturbance": "band",       # "band" | "scenario": the internal model of x0
    "resonator_radius": 0.9995,  # pole radius of the scenario resonators
    "band_lo_hz": 50.0,
    "band_hi_hz": 60.0,
    "sensor_noise_v": 1e-3,      # LQG: sensor noise RMS assumed by the Kalman filter
    "disturbance_rms_v": 0.3,    # LQG: RMS of x0 assumed by the Kalman filter
    "model_order": 0,            # LQG: balanced truncation of the design model to this many states (0: exact)
    "stable_compensator": False,  # LQG: raise sensor_noise_v until the compensator itself is stable
}
# stable_compensator: sensor_noise_v * 10^(k/8), k = 0..STABLE_SEARCH_STEPS (3 decades, 8 per decade)
STABLE_SEARCH_STEPS = 24
DISTURBANCES = ("band", "scenario")


# -- models ---------------------------------------------------------------------------------------------
def fir_realisation(weights: np.ndarray):
    """Exact shift-register realisation of FIR taps (4, 5, N): (Ap sparse, Bp, Cp, Dp), inputs v = [x0, u].

    State p(n) = [v(n-1), ..., v(n-N+1)] (row index (k-1)*5 + i)."""
    w = np.asarray(weights, dtype=np.float64)
    n_out, n_in, taps = w.shape
    n = n_in * max(taps - 1, 1)
    ap = sp.eye(n, n, k=-n_in, format="csr") if taps > 1 else sp.csr_matrix((n, n))
    bp = np.zeros((n, n_in))
    bp[:n_in, :] = np.eye(n_in)
    cp = np.zeros((n_out, n))
    if taps > 1:
        cp[:, :] = np.transpose(w[:, :, 1:], (0, 2, 1)).reshape(n_out, -1)
    dp = w[:, :, 0].copy()
    return ap, bp, cp, dp


def reduce_fir_realisation(ap, bp, cp, dp, order: int):
    """Balanced truncation of an FIR shift-register realisation to ``order`` states.

    The shift register's controllability Gramian is the identity (each state is one past input
    sample), so the balanced truncation is the projection onto the ``order`` dominant eigenvectors
    of the observability Gramian Wo (the Hankel singular values are sqrt(eig(Wo))): A_r = V'AV,
    B_r = V'B, C_r = CV, D unchanged. Stable (nilpotent A -> a contraction on the subspace is not
    guaranteed, so the result is checked). Returns (Ar, Br, Cr, Dr, hsv (descending))."""
    import scipy.linalg

    a = ap.toarray() if sp.issparse(ap) else np.asarray(ap)
    n = a.shape[0]
    if not 0 < order < n:
        return a, bp, cp, dp, None
    # Wo = sum_k (A')^k C'C A^k: for the shift register a finite sum, by the Lyapunov solver
    wo = scipy.linalg.solve_discrete_lyapunov(a.T, cp.T @ cp)
    ev, vec = np.linalg.eigh((wo + wo.T) / 2)
    keep = np.argsort(ev)[::-1]
    v = vec[:, keep[:order]]
    hsv = np.sqrt(np.maximum(ev[keep], 0.0))
    return v.T @ a @ v, v.T @ bp, cp @ v, dp.copy(), hsv


def statespace_realisation(plant):
    """(Ap, Bp, Cp, Dp) in the standard form of a ``StateSpacePlant`` (y = C x(n+1) + D v)."""
    a, b, c, d = plant.a, plant.b, plant.c, plant.d
    return sp.csr_matrix(a), b.copy(), c @ a, c @ b + d


def resonator_ar(freqs_hz, radius: float, fs_hz: float) -> np.ndarray:
    """AR coefficients a (q,) of x(n) = sum_i a_i x(n-i) + w with poles radius*exp(+-j 2 pi f / fs)."""
    poles = []
    for f in freqs_hz:
        z = radius * np.exp(2j * np.pi * f / fs_hz)
        poles += [z, np.conj(z)]
    den = np.real(np.poly(poles))
    return -den[1:]


def band_ar(lo_hz: float, hi_hz: float, fs_hz: float) -> np.ndarray:
    """AR coefficients from the poles of the 4th-order Butterworth band-pass (the noise generator)."""
    from scipy.signal import butter

    _, den = butter(4, [lo_hz, hi_hz], btype="bandpass", fs=fs_hz)
    den = den / den[0]
    return -den[1:]


def ar_companion(a: np.ndarray):
    """Companion form of the AR model on h(n) = [x(n), ..., x(n-q+1)]: h(n+1) = Ah h + e0 w(n+1)."""
    q = len(a)
    ah = np.zeros((q, q))
    ah[0, :] = a
    ah[1:, :-1] = np.eye(q - 1)
    return ah


def ar_modal(ah: np.ndarray):
    """A well-conditioned realisation of the AR model: the real block-diagonal (modal) form of the
    companion matrix, m = T h. Returns (Am, T, T^-1). The companion state's Riccati solutions reach
    1e12 for the 50-60 Hz band poles (ill-conditioned, and too much for doubling); the modal ones are
    of order 1e2, and the QZ and doubling answers then agree to 1e-13."""
    import scipy.linalg

    ev, vec = np.linalg.eig(ah)                   # LAPACK: conjugate pairs adjacent, as cdf2rdf needs
    wr, vr = scipy.linalg.cdf2rdf(ev, vec)
    return np.ascontiguousarray(wr), np.linalg.inv(vr), np.ascontiguousarray(vr)


def augment(ap, bp, cp, dp, ah, t_h: np.ndarray | None = None):
    """Augmented (A sparse, B, C, D, G) of the plant with the x0 model; G the process-noise input.

    ah: the x0 model's state matrix in the coordinates m = T h of the companion state h (``t_h`` = T,
    default the identity: the companion form itself)."""
    n, q = ap.shape[0], ah.shape[0]
    t_h = np.eye(q) if t_h is None else np.asarray(t_h)
    e0 = np.zeros((1, q))
    e0[0, 0] = 1.0
    out = e0 @ np.linalg.inv(t_h) if q else e0         # x0(n) = e0' h = e0' T^-1 m
    a = sp.bmat([[ap, sp.csr_matrix(bp[:, :1] @ out)], [None, sp.csr_matrix(ah)]], format="csr")
    b = np.vstack([bp[:, 1:], np.zeros((q, N_ACTUATORS))])
    c = np.hstack([cp, dp[:, :1] @ out])
    d = dp[:, 1:].copy()
    g = np.zeros((n + q, 1))
    g[n:, 0] = t_h[:, 0]                                # h(n+1) = Ah h + e0 w  ->  m: T e0 w
    return a, b, c, d, g


def solve_dare_doubling(a, b, q, r, s=None, tol: float = 1e-13, max_iter: int = 80):
    """Stabilising solution X of the discrete Riccati equation (scipy's ``solve_discrete_are`` form)
        A'XA - X - (A'XB + S)(R + B'XB)^-1 (B'XA + S') + Q = 0
    by the structure-preserving doubling algorithm (Chu, Fan, Lin 2005): each step squares the
    closed-loop spectrum, so ~log2(1 / (1 - rho)) steps of a few n x n products and one solve, against
    the QZ decomposition of a 2n pencil (several times slower at n = 250). Returns (X, steps) or
    (None, steps) when it did not converge (the caller then falls back to python-control)."""
    a, b, q, r = (np.asarray(m, dtype=np.float64) for m in (a, b, q, r))
    n = a.shape[0]
    if s is not None and np.any(s):
        rs = np.linalg.solve(r, np.asarray(s, dtype=np.float64).T)      # R^-1 S'
        a = a - b @ rs
        q = q - s @ rs
    g = b @ np.linalg.solve(r, b.T)
    h = (q + q.T) / 2
    g = (g + g.T) / 2
    eye = np.eye(n)
    for step in range(1, max_iter + 1):
        w = eye + g @ h
        wa = np.linalg.solve(w, a)                                         # W^-1 A
        wg = np.linalg.solve(w, g)                                         # W^-1 G
        h_new = h + a.T @ h @ wa
        g = g + a @ wg @ a.T
        a = a @ wa
        h_new = (h_new + h_new.T) / 2
        g = (g + g.T) / 2
        delta = np.abs(h_new - h).max()
        h = h_new
        if not np.all(np.isfinite(h)):
            return None, step
        if delta <= tol * max(np.abs(h).max(), 1e-300):
            return h, step
    return None, max_iter


def _riccati_gain(a, b, q, r, s):
    """(K, X) with K = (R + B'XB)^-1 (B'XA + S'), X from doubling, else from ``control.dlqr``."""
    x, _ = solve_dare_doubling(a, b, q, r, s)
    if x is None:
        import control

        k, x, _ = control.dlqr(a, b, q, r, s)
        return np.asarray(k), np.asarray(x)
    k = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a + s.T)
    return k, x


def lq_gain(a, b, c, d, effort_weight: float):
    """LQR gain K (4, nz) of J = sum ||C z + D u||^2 + rho ||u||^2 (the ``control.dlqr`` problem with
    the cross term N = C'D), solved by doubling (``solve_dare_doubling``; python-control's QZ solver
    as the fallback); (K, P, closed-loop eigenvalues)."""
    ad = a.toarray() if sp.issparse(a) else np.asarray(a)
    q = c.T @ c
    r = d.T @ d + effort_weight * np.eye(d.shape[1])
    nn = c.T @ d
    k, p = _riccati_gain(ad, b, q, r, nn)
    return k, p, np.linalg.eigvals(ad - b @ k)


def kalman_gain(a, c, g, qn: float, rn: float):
    """Steady-state predictor gain L (nz, 4) of the Kalman filter (the ``control.dlqe`` problem:
    process noise G w, var(w) = qn; sensor noise var rn I), by doubling on the dual Riccati equation;
    (L, P, eigenvalues of A - L C)."""
    ad = a.toarray() if sp.issparse(a) else np.asarray(a)
    qq = qn * (g @ g.T)
    rr = rn * np.eye(c.shape[0])
    lt, p = _riccati_gain(ad.T, c.T, qq, rr, np.zeros((ad.shape[0], c.shape[0])))
    # dlqe's L = A P C' (C P C' + R)^-1 = (the dual LQ gain)'
    return lt.T, p, np.linalg.eigvals(ad - lt.T @ c)


def compensator_radius(a, b, c, d, k, l) -> float:
    """Spectral radius of the LQG compensator on its own (drives unclipped), i.e. of
    F = A - BK - LC + LDK (``LQG.frozen_state_space``). Above 1 the compensator is unstable: the loop
    is stable only while the plant's gain is what the model says wherever those poles sit, and a
    plant with less gain there (a model that overstates it out of band) closes an unstable loop."""
    ad = a.toarray() if sp.issparse(a) else np.asarray(a)
    return float(np.max(np.abs(np.linalg.eigvals(ad - b @ k - l @ c + l @ d @ k))))


def ar_output_variance(a: np.ndarray, n: int = 20000) -> float:
    """Variance of the AR process per unit driving-noise variance (from its impulse response)."""
    from scipy.signal import lfilter

    imp = np.zeros(n)
    imp[0] = 1.0
    h = lfilter([1.0], np.concatenate([[1.0], -a]), imp)
    return float(h @ h)


def _disturbance_ar(name: str, opts: dict, ctx: DesignContext):
    require(opts["disturbance"] in DISTURBANCES,
            f"{name}: option disturbance={opts['disturbance']!r}; accepted: {', '.join(DISTURBANCES)}")
    require(0 < opts["resonator_radius"] < 1, f"{name}: option resonator_radius must lie in (0, 1)")
    require(0 < opts["band_lo_hz"] < opts["band_hi_hz"] < ctx.fs_hz / 2,
            f"{name}: options band_lo_hz < band_hi_hz must lie in (0, fs/2)")
    require(opts["effort_weight"] > 0, f"{name}: option effort_weight must be > 0")
    if opts["disturbance"] == "scenario":
        from plants.scenarios import make_scenario

        scen = make_scenario(ctx.scenario, ctx.fs_hz)
        if scen.tonal:
            return resonator_ar(scen.tones_hz, opts["resonator_radius"], ctx.fs_hz), f"resonators at {list(scen.tones_hz)} Hz"
    return band_ar(opts["band_lo_hz"], opts["band_hi_hz"], ctx.fs_hz), \
        f"Butterworth {opts['band_lo_hz']:g}-{opts['band_hi_hz']:g} Hz band poles"


# -- in-process design cache: the same (model, weights, disturbance model) gives the same gains -------------
_DESIGN_CACHE: dict = {}
_DESIGN_CACHE_SIZE = 16


def _key(*parts) -> str:
    import hashlib

    h = hashlib.sha256()
    for part in parts:
        if sp.issparse(part):
            part = part.toarray()
        if isinstance(part, np.ndarray):
            h.update(str(part.shape).encode())
            h.update(np.ascontiguousarray(part, dtype=np.float64).tobytes())
        else:
            h.update(repr(part).encode())
    return h.hexdigest()


def cached(kind: str, fn, *args):
    """fn(*args), remembered in-process under the arrays' bytes (designs are deterministic)."""
    key = (kind, _key(*args))
    if key not in _DESIGN_CACHE:
        if len(_DESIGN_CACHE) >= _DESIGN_CACHE_SIZE:
            _DESIGN_CACHE.pop(next(iter(_DESIGN_CACHE)))
        _DESIGN_CACHE[key] = fn(*args)
    return _DESIGN_CACHE[key]


def _check_model_stable(name: str, ap) -> None:
    ad = ap.toarray() if sp.issparse(ap) else np.asarray(ap)
    if ad.size:
        rho = float(np.max(np.abs(np.linalg.eigvals(ad))))
        require(rho < 1.0, f"{name}: the plant model is unstable (spectral radius {rho:.4f} >= 1); "
                           "LQ design needs a stable model")


class _LQBase(Controller):
    def _design(self, ap, bp, cp, dp, nilpotent: bool = False):
        """LQ gain on the model augmented with the disturbance model. ``nilpotent``: ap is an FIR shift
        register (stable by construction: the eigenvalue check is skipped)."""
        opts = self.options
        if not nilpotent:
            _check_model_stable(self.name, ap)
        a_ar, self.disturbance_model = _disturbance_ar(self.name, opts, self.ctx)
        # the x0 model in modal coordinates m = T h (h = [x0(n), ..., x0(n-q+1)]): well conditioned
        am, self.t_h, self.t_h_inv = ar_modal(ar_companion(a_ar))
        self.ar = a_ar
        self.a, self.b, self.c, self.d, self.g = augment(ap, bp, cp, dp, am, self.t_h)
        self.n_plant = ap.shape[0]
        self.k, self.p_lqr, self.eig_lqr = cached("dlqr", lq_gain, self.a, self.b, self.c, self.d,
                                                  opts["effort_weight"])
        self._kt = np.ascontiguousarray(self.k.T)
        self._bt = np.ascontiguousarray(self.b.T)
        self.spectral_radius = float(np.max(np.abs(self.eig_lqr)))

    def info(self) -> dict:
        return {"spectral_radius_closed_loop": self.spectral_radius, "states": int(self.a.shape[0]),
                "disturbance_model": self.disturbance_model, "options": dict(self.options)}


class LQR(_LQBase):
    """LQR with full plant state (simulation only) and a resonator model of x0.

    Options: ``effort_weight`` (0.1), ``disturbance`` ("scenario": resonators at the scenario's
    tones, band model otherwise; or "band"), ``resonator_radius`` (0.9995), ``band_lo_hz``,
    ``band_hi_hz`` (50, 60). The true plant is ``ctx.plant`` (FIR or state-space; not ``rig``).
    For an FIR plant the state is the drive history itself, kept in a ring buffer (one (B, 5(N-1))
    x (5(N-1), 4) product per step)."""

    name = "lqr"
    uses_reference = True

    def __init__(self, ctx: DesignContext | None = None, plant=None):
        from plants.registry import make_plant

        self.ctx = ctx = ctx or DesignContext()
        self.options = parse_options(self.name, ctx.options, dict(LQ_DEFAULTS, disturbance="scenario"))
        for key in ("sensor_noise_v", "disturbance_rms_v", "model_order"):
            require(key not in ctx.options, f"lqr: option {key!r} is for lqg (lqr knows the state)")
        if plant is None:
            require(not ctx.plant.startswith("rig"),
                    f"lqr needs the full plant state: simulation plants only (got {ctx.plant!r})")
            plant = make_plant(ctx.plant, batch_size=1, seed=ctx.seed)
        require(getattr(plant, "linear", True), "lqr needs the full plant state: simulation plants only")
        self.fir_taps = None
        if hasattr(plant, "weights"):
            w = plant.weights
            require(w.ndim == 3, f"lqr: plant {ctx.plant!r} has a different member per batch row; "
                                 "use perturbed:TIER:SEED")
            real = fir_realisation(w)
            self.fir_taps = int(w.shape[2])
        elif all(hasattr(plant, m) for m in "abcd"):
            real = statespace_realisation(plant)
        else:
            require(False, f"lqr needs the full plant state: cannot realise plant {ctx.plant!r}")
        self.ap, self.bp, self.cp, self.dp = real
        self._apt = self.ap.T.tocsr()
        self._bpt = np.ascontiguousarray(self.bp.T)
        self._design(*real, nilpotent=self.fir_taps is not None)
        self.q = self.a.shape[0] - self.n_plant
        self._kpt = np.ascontiguousarray(self._kt[:self.n_plant])
        # the gain on the companion state h = [x0(n), ..., x0(n-q+1)] (the design's m = T h)
        self.k_h = self.k[:, self.n_plant:] @ self.t_h
        self._kht = np.ascontiguousarray(self.k_h.T)
        self.reset(ctx.batch_size)

    def reset(self, batch_size: int) -> None:
        self.batch_size = batch_size
        if self.fir_taps is not None:
            # p(n) = [v(n-1), ..., v(n-N+1)]: a ring of the drives v = [x0, u], newest first
            self.v_hist = History(batch_size, self.n_plant // (1 + N_ACTUATORS), (1 + N_ACTUATORS,))
        else:
            self.pstate = np.zeros((batch_size, self.n_plant))
        self.h_hist = History(batch_size, self.q)
        self._v = np.empty((batch_size, 1 + N_ACTUATORS))

    def step(self, sensors_v, reference_v=None):
        require(reference_v is not None, "lqr needs the exciter drive x0 (full state)")
        x0 = np.asarray(reference_v, dtype=np.float64).reshape(-1)
        self.h_hist.push(x0)
        b = self.batch_size
        p = self.v_hist.window().reshape(b, -1) if self.fir_taps is not None else self.pstate
        u = -(p @ self._kpt + self.h_hist.window() @ self._kht)
        v = self._v
        v[:, 0] = x0
        np.clip(u, -DRIVE_LIMIT_V, DRIVE_LIMIT_V, out=v[:, 1:])
        if self.fir_taps is not None:
            self.v_hist.push(v)
        else:
            self.pstate = np.asarray(self.pstate @ self._apt) + v @ self._bpt
        return u

    def frozen_state_space(self):
        """(A, B, C, D): input [y(n-1) (4), x0(n)], output u(n) (4) (drives assumed unclipped).
        State q(n) = [p(n), h(n-1)]."""
        n, q = self.n_plant, self.q
        kp, kh = self.k[:, :n], self.k_h
        sh = np.eye(q, k=-1)
        e0 = np.zeros((q, 1))
        e0[0, 0] = 1.0
        cq = np.hstack([-kp, -kh @ sh])
        dx = -kh @ e0                                            # (4, 1)
        ap = self.ap.toarray()
        bp0, bpu = self.bp[:, :1], self.bp[:, 1:]
        a = np.zeros((n + q, n + q))
        a[:n, :n] = ap
        a[:n] += bpu @ cq
        a[n:, n:] = sh
        bx = np.vstack([bp0 + bpu @ dx, e0])
        b = np.hstack([np.zeros((n + q, N_SENSORS)), bx])
        d = np.hstack([np.zeros((N_ACTUATORS, N_SENSORS)), dx])
        return a, b, cq, d


class LQG(_LQBase):
    """LQG: the LQR gain on a steady-state Kalman predictor from the four sensors (``dlqe``).

    Designed on ``ctx.model`` (FIR taps, default ``fir``) only. Options: ``effort_weight`` (0.1),
    ``disturbance`` ("band" default; "scenario" gives it the tones, which DDPG is not given),
    ``resonator_radius``, ``band_lo_hz``, ``band_hi_hz``, ``sensor_noise_v`` (1e-3 V),
    ``disturbance_rms_v`` (0.3 V), ``model_order`` (0: the exact FIR realisation; n > 0: its
    balanced truncation to n states), ``stable_compensator`` (False; True: the least sensor noise
    ``sensor_noise_v * 10^(k/8)``, k = 0..24, whose compensator is itself stable, a design-time
    robustness rule that uses the model only; ``info()["sensor_noise_design_v"]`` says which). Measured on the shipped model, where the large out-of-band gains
    dominate the Hankel singular values: 80 states leave a 27 % error in the 55 Hz response (relative
    to the largest in-band gain) and 150 states leave 5 %; only the Hankel rank (196) is exact. So the
    default stays exact, and the design speed comes from doubling and the cache instead.

    ``step`` runs the predictor in observer form (``observer_form``): the same recursion as
    z^(n) = A z^(n-1) + B s(n-1) + L (y(n-1) - C z^(n-1) - D s(n-1)), u(n) = -K z^(n) with s the
    applied (clipped) drives, but with the drive-history states of the exact FIR realisation taken
    from the drive history itself (their Kalman gain is zero), so only N - 1 + q states are filtered."""

    name = "lqg"
    uses_reference = False

    def __init__(self, ctx: DesignContext | None = None, model_weights=None):
        self.ctx = ctx = ctx or DesignContext()
        self.options = opts = parse_options(self.name, ctx.options, LQ_DEFAULTS)
        require(opts["sensor_noise_v"] > 0 and opts["disturbance_rms_v"] > 0,
                "lqg: options sensor_noise_v and disturbance_rms_v must be > 0")
        require(opts["model_order"] >= 0, f"lqg: option model_order must be >= 0, got {opts['model_order']}")
        if model_weights is None:
            w = design_weights(ctx.model)
        else:
            from agents.linear_models import check_fir_model

            w = check_fir_model(model_weights)
        real = fir_realisation(w)
        self.hsv = None
        self.reduced = 0 < opts["model_order"] < real[0].shape[0]
        if self.reduced:
            *real, self.hsv = cached("balred", reduce_fir_realisation, *real, opts["model_order"])
        self._design(*real, nilpotent=not self.reduced)
        qn = opts["disturbance_rms_v"] ** 2 / ar_output_variance(self.ar)
        sn = opts["sensor_noise_v"]
        steps = STABLE_SEARCH_STEPS if opts["stable_compensator"] else 0
        for k in range(steps + 1):
            sn = opts["sensor_noise_v"] * 10 ** (k / 8)
            self.l, self.p_kf, self.eig_kf = cached("dlqe", kalman_gain, self.a, self.c, self.g, qn, sn ** 2)
            self.compensator_radius = compensator_radius(self.a, self.b, self.c, self.d, self.k, self.l)
            if self.compensator_radius < 1.0:
                break
        else:
            require(not steps, f"lqg: no stable compensator up to sensor_noise_v = {sn:.3g} V "
                               f"(spectral radius {self.compensator_radius:.4f}); raise effort_weight")
        self.sensor_noise_design_v = sn
        self.qn, self.rn = qn, sn ** 2
        self.spectral_radius_estimator = float(np.max(np.abs(self.eig_kf)))
        self.form = self.observer_form()
        am, bm, cm, dm, f, bf, df = self.form
        self.nx, self.nf, self.lh = am.shape[0], f.shape[0], f.shape[2]
        # one product per step: [x(n+1); u(n)] = [x, y, f] @ M^T
        self._mt = np.ascontiguousarray(np.block([[am, bm, bf], [cm, dm, df]]).T)
        self._ft = np.ascontiguousarray(np.transpose(f, (2, 1, 0)).reshape(-1, self.nf))   # rows k*4 + a
        self.reset(ctx.batch_size)

    def reset(self, batch_size: int) -> None:
        self.batch_size = batch_size
        self.xyf = np.zeros((batch_size, self.nx + N_SENSORS + self.nf))
        self.s_hist = History(batch_size, self.lh, (N_ACTUATORS,))          # s(n-1-k), newest first

    def step(self, sensors_v, reference_v=None):
        b, nx = self.batch_size, self.nx
        xyf = self.xyf
        xyf[:, nx:nx + N_SENSORS] = sensors_v
        xyf[:, nx + N_SENSORS:] = self.s_hist.window().reshape(b, -1) @ self._ft
        w = xyf @ self._mt
        xyf[:, :nx] = w[:, :nx]
        u = w[:, nx:]
        self.s_hist.push(np.clip(u, -DRIVE_LIMIT_V, DRIVE_LIMIT_V))
        return u

    def info(self) -> dict:
        out = super().info()
        out["spectral_radius_estimator"] = self.spectral_radius_estimator
        out["spectral_radius_compensator"] = self.compensator_radius
        out["sensor_noise_design_v"] = self.sensor_noise_design_v
        out["filtered_states"] = int(self.nx)
        if self.reduced:
            out["model_order"] = int(self.options["model_order"])
            out["hsv_truncated_rel"] = float(self.hsv[self.options["model_order"]] / self.hsv[0])
        return out

    def observer_form(self, tol: float = 1e-6):
        """The compensator exactly as ``step`` computes it, applied (clipped) drives included, in a
        small form that exploits the FIR realisation: the estimate of the drive-history states is the
        drive history itself (the Kalman gain on those states is zero up to round-off: no noise
        enters them), so only the exciter-history and resonator states (nx = N - 1 + q) are filtered.

        Returns (A (nx, nx), B (nx, 4), C (4, nx), D (4, 4), F (8, 4, N), Bf (nx, 8), Df (4, 8)):
            f(n) = sum_k F[:, :, k] s(n-1-k),   s = the applied drives (clip(u, +-2 V)),
            x(n+1) = A x(n) + B y(n-1) + Bf f(n),   u(n) = C x(n) + D y(n-1) + Df f(n),   x(0) = 0.
        f = [the model's prediction of the drives' contribution to y(n-1) (4); the LQ gain on the
        drive history (4)]; x(n) = the estimate of the exciter states after sample n-1. ``tol``:
        the largest Kalman gain on the drive-history states accepted, relative to the largest gain."""
        a = self.a.toarray()
        nz, n = a.shape[0], self.n_plant
        if self.reduced:
            # no drive-history states: x = z^ (all of it), f = s(n-1)
            am = a - self.l @ self.c
            bs = self.b - self.l @ self.d
            f = np.eye(N_ACTUATORS)[:, :, None]
            return am, self.l.copy(), -self.k @ am, -self.k @ self.l, f, bs, -self.k @ bs
        n_in = 1 + N_ACTUATORS
        taps = n // n_in + 1                                         # N, the FIR length
        idx = np.arange(nz)
        u_idx = idx[:n][idx[:n] % n_in != 0]                         # drive-history states
        e_idx = np.setdiff1d(idx, u_idx)                             # exciter history + resonators
        worst = float(np.abs(self.l[u_idx]).max()) if u_idx.size else 0.0
        require(worst <= tol * float(np.abs(self.l).max()),
                f"lqg: Kalman gain on the drive-history states is {worst:.3g}; the observer form needs ~0")
        require(np.abs(a[np.ix_(e_idx, u_idx)]).max(initial=0.0) == 0 and np.abs(self.b[e_idx]).max() == 0,
                "lqg: the exciter states depend on the drives; not an FIR realisation")
        ae, ce, le, ke = a[np.ix_(e_idx, e_idx)], self.c[:, e_idx], self.l[e_idx], self.k[:, e_idx]
        # g(n) = C_U z_U(n-1) + D s(n-1): z_U(n-1) holds s(n-1-k) at (k-1)*5 + 1 + a, k = 1..N-1
        f = np.zeros((2 * N_SENSORS, N_ACTUATORS, taps))
        f[:N_SENSORS, :, 0] = self.d
        for k in range(1, taps):
            cols = (k - 1) * n_in + 1 + np.arange(N_ACTUATORS)
            f[:N_SENSORS, :, k] = self.c[:, cols]
            # K_U z_U(n): z_U(n) holds s(n-k) = s(n-1-(k-1)) at the same columns
            f[N_SENSORS:, :, k - 1] = self.k[:, cols]
        am = ae - le @ ce
        bf = np.hstack([-le, np.zeros((len(e_idx), N_ACTUATORS))])
        c = -ke @ am
        d = -ke @ le
        df = np.hstack([ke @ le, -np.eye(N_ACTUATORS)])
        return am, le.copy(), c, d, f, bf, df

    def frozen_state_space(self):
        """(A, B, C, D) of the compensator: input y(n-1) (4), output u(n) (4), state q(n) = z^(n-1)
        (drives assumed unclipped): q(n+1) = F q + L y, u = -K F q - K L y, F = A - BK - LC + LDK."""
        a = self.a.toarray()
        f = a - self.b @ self.k - self.l @ self.c + self.l @ self.d @ self.k
        return f, self.l.copy(), -self.k @ f, -self.k @ self.l
