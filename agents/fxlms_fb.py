"""``fxlms-fb``: feedback FxLMS by internal model control (sensors only, the fair rival of DDPG).

The reference is synthesised from the sensors: the estimated disturbance
d^(n-1) = y(n-1) - sum_m s^[m] u(n-1-m), the sensor sample minus what the secondary-path
estimate s^ (the design model's x1..x4 -> d1..d4 taps) says the actuators put there, using the
drives as applied (clipped to +-2 V). The four channels of d^ are the references of a
multichannel FxLMS (``agents.fxlms.FxLMSCore``, 4 references x 4 actuators x ``taps``), whose
filters therefore learn to *predict* the disturbance one sample ahead and cancel it:
u(n) = sum_k sum_i w[k, i, :] d^_i(n-1-k). With a perfect model the loop is exactly the
feed-forward problem on d^; with a mismatched model (``rig``) it is a feedback loop whose
stability the divergence guard watches.

Default step: a schedule, ``mu`` 0.04 falling to ``mu_final`` 0.004 with time constant ``mu_decay_s``
4 s. Why (fir/sim1, 30 s after 5 s, seed 0; the worst cell is sensor 1 at 55 Hz): with a constant step
the 55 Hz cell is stuck near 75 % for any mu from 0.005 to 0.02 (72.9 / 75.7 / 75.0 % at 0.02 / 0.01 /
0.005) while 52 and 58 Hz improve with mu. Two effects set it. The secondary paths are badly
conditioned at 55 Hz (singular values 0.88 ... 0.011, next to the 54.3 Hz plate mode), so the part of
the 55 Hz disturbance in the weak direction converges at a rate ~ mu sigma_min^2, i.e. slowly; and a
large constant step makes the filters jitter at the 3 Hz beat of neighbouring tones, which moves
52 and 58 Hz energy to 55 Hz (the sideband floor). A large step early converges the strong modes and
the weak direction's start; the small final step removes the jitter floor. Measured with the schedule:
worst cell 85.3 % (was 75.7 %), every cell of Tables 1 and 2 at least the paper's DDPG. Tried and not
taken: longer filters (taps 32: worse, 70 %), a single reference channel (sum/d1..d4: 64-70 %),
whitening (below: 26-65 %), and ``precondition`` (a band inverse of the secondary paths in front of the
drives: 95 % on fir/sim1, but its out-of-band gain makes the IMC loop unstable on every mismatched plant
-- the guard trips on rig and on all four perturbed:medium members, even at mu 0.001).
Set ``mu_decay_s`` 0 for a constant step. On ``rig`` (the emulated experiment: the fir model is a
mismatched model there) the IMC loop grows with the early large step and the guard stops the controller
before the scored window (diverged, no control); the former constant 0.01 stayed under the guard but
amplified the vibration (RMS -21 / -49 / -49 / -55 %), so neither is usable there. The perturbed:medium
members 0..3 stay bounded (RMS reductions 23-66 %, none diverged).

Reference whitening (option ``whiten`` = order p > 0). NLMS converges each tone's mode at a rate
proportional to that tone's share of the reference power, so a weak tone (sim1's 55 Hz, 0.12 V next
to 0.40 and 0.36 V) converges several times slower than the strong ones, and a larger step size
destabilises the strong ones first. With whitening the controller first listens for
``whiten_seconds`` (no control), estimates the autocorrelation of d^ (per batch row, all reference
channels pooled), and designs the order-p prediction-error filter h = [1, -a] (Levinson,
``scipy.linalg.solve_toeplitz``; ``whiten_ridge`` adds that fraction of the power as a white floor,
which bounds the notch depth). The FxLMS reference is then h * d^, whose tones have nearly equal power,
so all of them converge at the same rate. It uses the sensors only. A frozen controller's filters
are W * h (``effective_imc``). Off by default. On fir/sim1 it lifted the worst PSD peak from 78 % to
92 % on one identified model and lowered it from 76 % to 59 % on the next. It also hurt exp2/exp3 (the
sideband jitter of LMS between tones 3 Hz apart, not the convergence rate, seems to set the 55 Hz
floor).
"""
from __future__ import annotations

import numpy as np

from agents.base import DRIVE_LIMIT_V, N_ACTUATORS, N_SENSORS, Controller, DesignContext
from agents.fxlms import FXLMS_DEFAULTS, _core_from_ctx, _f64, _imc_head, _imc_push
from agents.linear_models import History

FB_DEFAULTS = dict(FXLMS_DEFAULTS, mu=0.04, mu_final=0.004, mu_decay_s=4.0, taps=16, leakage=0.0,
                   reference="all", whiten=0, whiten_seconds=1.0, whiten_ridge=0.01)
REFERENCES = ("all", "sum", "d1", "d2", "d3", "d4")


class FeedbackFxLMS(Controller):
    """Feedback (IMC) multichannel NFxLMS on the estimated disturbance of all four sensors.

    Given: ``ctx.model``'s secondary paths only (or ``secondary_path`` (4, 4, N)). Options as
    ``fxlms`` with defaults ``mu`` 0.04 -> ``mu_final`` 0.004 over ``mu_decay_s`` 4 s (the step-size
    schedule, see the module docstring), ``taps`` 16 (per reference channel), ``leakage`` 0,
    ``reference`` ("all": the four d^ channels; "sum": their mean; "d1".."d4": one of them),
    ``normalised`` True, ``eps`` 1e-6 V^2, ``coef_limit`` 1e3, ``error_limit_v`` 20 V, ``whiten``
    (0: off; p > 0: whiten the reference by an order-p prediction-error filter designed after
    ``whiten_seconds`` (1 s) of listening, white floor ``whiten_ridge`` (0.01); see the module docstring).
    ``info()``: {"diverged", "diverged_rows", "adapting", "max_abs_coef", "whitened"}."""

    name = "fxlms-fb"
    uses_reference = False

    def __init__(self, ctx: DesignContext | None = None, secondary_path=None):
        ctx = ctx or DesignContext()
        from agents.linear_models import parse_options, require

        ref = parse_options(self.name, ctx.options, FB_DEFAULTS)["reference"]
        require(ref in REFERENCES, f"{self.name}: option reference={ref!r}; accepted: {', '.join(REFERENCES)}")
        self.reference = ref
        self._ref_mix = (np.eye(N_SENSORS) if ref == "all" else np.ones((N_SENSORS, 1)) / N_SENSORS
                         if ref == "sum" else np.eye(N_SENSORS)[:, [int(ref[1]) - 1]])   # (4, n_ref)
        self.options, self.core = _core_from_ctx(self.name, ctx, FB_DEFAULTS, secondary_path,
                                                 n_ref=self._ref_mix.shape[1])
        o = self.options
        require(o["whiten"] >= 0 and o["whiten_seconds"] > 0 and o["whiten_ridge"] > 0,
                f"{self.name}: options whiten >= 0, whiten_seconds > 0 and whiten_ridge > 0 required")
        self.whiten_order = int(o["whiten"])
        self.whiten_steps = max(1, int(round(o["whiten_seconds"] * ctx.fs_hz)))
        self.h_white = None          # (B or 1, p + 1) prediction-error filters, once designed
        s = self.core.s_hat                                           # (4j, 4a, N)
        self.n_sec = s.shape[2]
        # s_model[(m, a), j] = s[j, a, m]: y^_u(n) = u-window (B, N*4) @ s_model
        self._s_model = np.ascontiguousarray(np.transpose(s, (2, 1, 0)).reshape(-1, N_SENSORS))
        self._mix = np.ascontiguousarray(self._ref_mix, dtype=np.float64)
        # head kernel + one BLAS product + tail kernel per step, unless whitening (Python) sits in between
        self._fused = not self.whiten_order
        self.reset(ctx.batch_size)

    def reset(self, batch_size: int) -> None:
        self.core.reset(batch_size)
        # applied drives, newest first: the ring u_buf[pos_u:pos_u + N] (written twice, see agents.fxlms)
        self.u_buf = np.zeros((batch_size, 2 * self.n_sec, N_ACTUATORS))
        self.pos_u = 0
        self._d_hat = np.zeros((batch_size, N_SENSORS))
        self._su = np.zeros((batch_size, N_SENSORS))
        self._ref = np.zeros((batch_size, self._ref_mix.shape[1]))
        if self.whiten_order:
            n_ref = self._ref_mix.shape[1]
            self.d_hist = History(batch_size, self.whiten_order + 1, (n_ref,))
            if self.core.w_frozen is None:           # adapting: listen and design again
                self.h_white = None
            elif self.h_white is not None and self.h_white.shape[0] != batch_size:
                self.h_white = np.ascontiguousarray(np.broadcast_to(self.h_white[:1], (batch_size, self.whiten_order + 1)))
            self.acf = np.zeros((batch_size, self.whiten_order + 1))
            self.listened = 0

    def _design_whitener(self) -> None:
        from scipy.linalg import solve_toeplitz

        p = self.whiten_order
        h = np.empty((self.acf.shape[0], p + 1))
        for row, r in enumerate(self.acf / max(self.listened, 1)):
            r = r.copy()
            r[0] = r[0] * (1.0 + self.options["whiten_ridge"]) + 1e-300
            h[row, 0] = 1.0
            h[row, 1:] = -solve_toeplitz(r[:p], r[1:p + 1])
        self.h_white = h
        self.core.steps = 0          # wait for full filtered-reference windows before adapting

    def _whiten(self, ref: np.ndarray) -> np.ndarray:
        self.d_hist.push(ref)
        win = self.d_hist.window()                                       # (B, p + 1, n_ref)
        if self.h_white is None:
            self.acf += np.einsum("bi,bki->bk", win[:, 0], win)
            self.listened += 1
            if self.listened >= self.whiten_steps:
                self._design_whitener()
            return np.zeros_like(ref)
        return np.einsum("bk,bki->bi", self.h_white, win)

    def freeze(self, frozen: bool = True) -> None:
        """Stop (or resume) adapting; frozen filters survive ``reset`` (see ``FxLMSCore.freeze``)."""
        self.core.freeze(frozen)

    def disturbance_estimate(self, sensors_v: np.ndarray) -> np.ndarray:
        """d^(n-1) = y(n-1) - S^ u up to n-1, (B, 4) V."""
        return _f64(sensors_v) - self._model_drive_part()

    def _model_drive_part(self) -> np.ndarray:
        """sum_m S^[m] u(n-1-m) (B, 4) V, one BLAS product over the drive ring (the newest N applied drives)."""
        b, p = self.u_buf.shape[0], self.pos_u
        uwin = self.u_buf.reshape(b, -1)[:, p * N_ACTUATORS:(p + self.n_sec) * N_ACTUATORS]
        return np.matmul(uwin, self._s_model, out=self._su)

    def step(self, sensors_v, reference_v=None):
        y = _f64(sensors_v)
        c = self.core
        if self._fused:
            _imc_head(y, self._model_drive_part(), self._mix, c.w, c.v_buf, c.v_lo, c.r_buf, c.power, c.diverged, c.u_pre,
                      c._ist, c._par, self._d_hat, self._ref)
            c._filter()
            self.pos_u = c._finish(self.u_buf, self.pos_u, DRIVE_LIMIT_V)
            return c._u
        c.adapt(y)
        d_hat = self.disturbance_estimate(y)
        ref = d_hat if self.reference == "all" else d_hat @ self._ref_mix
        if self.whiten_order:
            ref = self._whiten(ref)
        u = c.push_reference(ref)
        self.pos_u = _imc_push(u, self.u_buf, self.pos_u, DRIVE_LIMIT_V)
        return u

    def info(self) -> dict:
        c = self.core
        return {"diverged": bool(c.diverged.any()), "diverged_rows": int(c.diverged.sum()),
                "adapting": bool(c.adapting), "max_abs_coef": float(c.max_abs_coef),
                "whitened": self.h_white is not None, "options": dict(self.options)}

    def frozen_filters(self) -> np.ndarray:
        """Control filters (B, 4 actuators, 4 reference channels, taps):
        u_a(n) = sum_i sum_k f[a, i, k] d^_i(n-1-k)."""
        return np.transpose(self.core.filters(), (0, 3, 2, 1))

    def effective_imc(self, row: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The frozen controller of batch row ``row`` in IMC form: (W (4 actuators, 4 sensors, L),
        G (4 sensors, 4 actuators, N)) with
            r(n-1) = y(n-1) - sum_m G[:, :, m] u(n-1-m)   (u: the applied, clipped drives),
            u_a(n) = sum_j sum_k W[a, j, k] r_j(n-1-k).
        The reference mix (option ``reference``) and the pre-filter (``precondition``) are folded into W."""
        from agents.fxlms import fold_prefilter

        f = self.frozen_filters()[row]                                   # (4c, n_ref, L)
        if self.whiten_order:
            from agents.linear_models import require

            require(self.h_white is not None, f"{self.name}: the whitening filter is not designed yet")
            h = self.h_white[row if self.h_white.shape[0] > 1 else 0]
            f = np.stack([[np.convolve(f[c, i], h) for i in range(f.shape[1])] for c in range(f.shape[0])])
        f = np.einsum("cik,ji->cjk", f, self._ref_mix)                   # on the four d^ channels
        return fold_prefilter(f, self.core.pre), self.core.s_hat.copy()

    def frozen_state_space(self, row: int = 0):
        """(A, B, C, D) of the frozen controller of batch row ``row`` (the drives assumed unclipped):
        input y(n-1) (4), output u(n) (4). State q(n) = [u(n-1), ..., u(n-N) (4N), d^(n-2), ...,
        d^(n-taps) (4(taps-1))]."""
        f, s = self.effective_imc(row)                         # (4a, 4i, L), (4j, 4a, N)
        n_sec, taps = self.n_sec, f.shape[2]
        nu, nd = N_ACTUATORS * n_sec, N_SENSORS * (taps - 1)
        # d^(n-1) = y - Su q_u,  Su[j, (m, a)] = s[j, a, m]
        su = np.transpose(s, (0, 2, 1)).reshape(N_SENSORS, nu)
        f0 = f[:, :, 0]                                        # (4a, 4i)
        fd = np.transpose(f[:, :, 1:], (0, 2, 1)).reshape(N_ACTUATORS, nd)  # columns (k-1, i)
        c = np.hstack([-f0 @ su, fd])
        d = f0.copy()
        n = nu + nd
        a = np.zeros((n, n))
        b = np.zeros((n, N_SENSORS))
        # q_u shift: new u(n) on top, then u(n-1).. moved down by 4
        a[:N_ACTUATORS, :] = c
        b[:N_ACTUATORS, :] = d
        a[N_ACTUATORS:nu, :nu - N_ACTUATORS] = np.eye(nu - N_ACTUATORS)
        if nd:
            # q_d shift: d^(n-1) = y - su q_u on top
            a[nu:nu + N_SENSORS, :nu] = -su
            b[nu:nu + N_SENSORS, :] = np.eye(N_SENSORS)
            a[nu + N_SENSORS:, nu:n - N_SENSORS] = np.eye(nd - N_SENSORS)
        return a, b, c, d
