"""``fxlms-id``: feed-forward FxLMS that first identifies the secondary paths of the plant it runs on.

FxLMS converges to the Wiener solution only when its secondary-path estimate is right. With a wrong one
(any plant but the design model) its fixed point is W = -(S^H S)^-1 S^H d per frequency, S^ the estimate
and S the truth: an oblique projection of the disturbance, which on this plant's badly conditioned
paths (singular values 0.88 ... 0.011 at 55 Hz) can *amplify* one sensor while it cancels the others.
That is `fxlms`'s failure on `perturbed:medium` (relative in-band path error 0.5-0.8): on 15 of 96
member x scenario cells a sensor got worse, up to -400 % at a tone (leaderboard/robustness.md).

The classical remedy is to identify the secondary paths on the plant itself (online secondary-path
modelling, Eriksson & Allie 1989; Kuo & Morgan, *Active Noise Control Systems*, ch. 3.4). This controller
does it in two phases, per batch row:

1. **Identification** (``id_seconds``, 1.5 s): no control; each actuator plays white Gaussian probe noise
   of ``probe_v`` (0.05 V) RMS, independent across actuators and rows (batch row r seeded by the design
   context's seed + r, as ``bench.evaluate`` seeds row r's exciter). The controller records the reference x0, its probe drives and the sensors, and fits by ridge
   least squares y_j(n) = sum_k p_j[k] x0(n-k) + sum_a sum_k s_ja[k] u_a(n-k) with N taps per input (the
   design model's N). Each input is scaled to unit RMS first, so the ridge ``id_ridge`` (1e-3 of the mean
   diagonal) shrinks the weak probe columns no more than the strong reference ones. The x0 terms absorb
   the disturbance, so the probe only has to beat the sensor noise and the model error.
2. **Design** (``wiener_start``): the causal Wiener filters of the identified model for the recorded
   reference (``agents.bound``'s effort-limited least squares, drives within 0.95 x 2 V), so that NFxLMS
   starts at its fixed point instead of crawling there along the weak directions (with exact paths, plain
   NFxLMS still amplified a sensor for 30 s on some members). **No harm**: minimising the *sum* of the
   sensors' powers may let one sensor grow (where the drives saturate even the oracle ``bound`` does:
   perturbed:medium:13, sensor 3 at 55 Hz, -41 %). So the design checks, on the identified model, each
   sensor's predicted RMS and 50-60 Hz spectrum against its uncontrolled one; while a sensor is predicted
   above ``no_harm_ratio`` (0.8) of its uncontrolled amplitude, its weight in the least squares is raised
   4x (at most ``no_harm_iterations``, 8, rounds).
3. **Watchdog**: the sensors' mean squares during identification are the row's uncontrolled reference
   (plus the small probe). While controlling, a running mean square per sensor (time constant
   ``watchdog_seconds``, 0.5 s) above ``watchdog_ratio`` squared (1.5 in amplitude) times it stops that row
   for good: filters zeroed, no adaptation, drives 0, reported in ``info()["stopped_rows"]``. An identified
   model can be wrong where the 50-tap FIR cannot describe the plant (the rig emulator: lightly damped
   modes ring longer than 50 ms, cubic isolators; the fit's residual is 23 % there against 1 % on FIR
   plants); there NFxLMS can drift and amplify, and the watchdog turns that into "no control".
4. **Control**: multichannel NFxLMS as ``fxlms`` (its options and defaults, shared engine
   ``agents.fxlms.FxLMSCore``) on the weighted error (the design's sensor weights, largest 1), the reference
   filtered by that row's identified paths.

It uses what ``fxlms`` uses (the sensors, its own drives and the exciter drive as reference) and nothing
of the true plant. The probe is vibration too: it is applied before control starts, inside the scored
window when the warm-up is shorter than ``id_seconds``. ``info()`` adds ``identified``, ``id_seconds``,
``probe_v`` and ``id_residual_rel`` (median over rows of the fit's residual RMS relative to the sensors'
RMS during identification).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from agents.base import DRIVE_LIMIT_V, N_ACTUATORS, N_SENSORS, Controller, DesignContext
from agents.fxlms import FXLMS_DEFAULTS, _core_from_ctx
from agents.linear_models import parse_options, require

ID_DEFAULTS = dict(FXLMS_DEFAULTS, id_seconds=1.5, probe_v=0.05, id_ridge=1e-3, wiener_start=True,
                   wiener_ridge=1e-4, no_harm_iterations=8, no_harm_ratio=0.8, watchdog_ratio=1.5,
                   watchdog_seconds=0.5, id_taps=0)


NO_HARM_BAND_HZ = (50.0, 60.0)   # the disturbance band the design checks the spectra in


def _predicted_worsening(d: np.ndarray, resp: np.ndarray, w: np.ndarray, start: int, fs_hz: float) -> np.ndarray:
    """Per sensor, the worst ratio controlled / uncontrolled that the model predicts for filters w (taps, 4)
    on its design record: the larger of the RMS ratio and the largest ratio of Hann-windowed spectra over the
    50-60 Hz bins where the uncontrolled spectrum is within 30 dB of its band maximum (amplitudes, not
    powers). d (T', 4) from ``start``, resp (T, 4 actuators, 4 sensors)."""
    from scipy.signal import lfilter

    e = d.copy()
    for a in range(N_ACTUATORS):
        e += lfilter(w[:, a], [1.0], resp[:, a, :], axis=0)[start:]
    win = np.hanning(len(d))[:, None]
    fd, fe = np.abs(np.fft.rfft(d * win, axis=0)), np.abs(np.fft.rfft(e * win, axis=0))
    f = np.fft.rfftfreq(len(d), 1.0 / fs_hz)
    band = (f >= NO_HARM_BAND_HZ[0]) & (f <= NO_HARM_BAND_HZ[1])
    fd, fe = fd[band], fe[band]
    sig = fd >= 10 ** (-30 / 20) * fd.max(axis=0, keepdims=True)
    spec = np.where(sig, fe / np.maximum(fd, 1e-300), 0.0).max(axis=0)
    rms = np.sqrt(np.mean(e ** 2, axis=0) / np.maximum(np.mean(d ** 2, axis=0), 1e-300))
    return np.maximum(spec, rms)


def identify_paths(x0: np.ndarray, drives_v: np.ndarray, sensors_v: np.ndarray, taps: int,
                   ridge: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Ridge least squares of one record: x0 (T,), drives (T, 4), sensors (T, 4) V, sensor n the answer to
    the drives up to n. Returns (primary (4, taps) V/V: x0 -> sensors, secondary (4 sensors, 4 actuators,
    taps) V/V, residual RMS / sensor RMS)."""
    from plants.identify import regressors

    x = np.column_stack([x0, drives_v])                                   # (T, 5)
    scale = np.sqrt(np.mean(x ** 2, axis=0))
    scale[scale == 0] = 1.0
    phi = regressors(x / scale, taps)                                     # (T, 5 taps)
    gram = phi.T @ phi
    lam = ridge * np.trace(gram) / gram.shape[0]
    w = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), phi.T @ sensors_v)   # (5 taps, 4)
    resid = float(np.sqrt(np.mean((sensors_v - phi @ w) ** 2)) / max(np.sqrt(np.mean(sensors_v ** 2)), 1e-300))
    w = w.T.reshape(N_SENSORS, 5, taps) / scale[None, :, None]
    return w[:, 0], np.ascontiguousarray(w[:, 1:]), resid


class IdentifiedFxLMS(Controller):
    """Feed-forward NFxLMS on x0 with per-row secondary paths identified online (module docstring).

    Options: ``id_seconds`` (1.5 s), ``probe_v`` (0.05 V RMS per actuator), ``id_ridge`` (1e-3),
    ``wiener_start`` (True), ``wiener_ridge`` (1e-4, relative), ``no_harm_iterations`` (8; 0: off),
    ``no_harm_ratio`` (0.8), ``watchdog_ratio`` (1.5), ``watchdog_seconds`` (0.5 s), ``id_taps`` (0: the
    design model's length, 50; longer fits plants that ring longer, e.g. the rig emulator: 150 taps with
    ``id_seconds`` 3 in the sim2real suite), and every option of ``fxlms`` with its defaults
    (``precondition`` excepted)."""

    name = "fxlms-id"
    uses_reference = True

    def __init__(self, ctx: DesignContext | None = None):
        ctx = ctx or DesignContext()
        opts = parse_options(self.name, ctx.options, ID_DEFAULTS)
        require(opts["id_seconds"] > 0, f"{self.name}: option id_seconds must be > 0, got {opts['id_seconds']}")
        require(0 < opts["probe_v"] <= 0.5, f"{self.name}: option probe_v must lie in (0, 0.5] V, got {opts['probe_v']}")
        require(opts["id_ridge"] > 0, f"{self.name}: option id_ridge must be > 0, got {opts['id_ridge']}")
        require(not opts["precondition"], f"{self.name}: option precondition is not supported")
        require(opts["watchdog_ratio"] >= 1 and opts["watchdog_seconds"] > 0,
                f"{self.name}: options watchdog_ratio >= 1 and watchdog_seconds > 0 required")
        require(opts["wiener_ridge"] > 0 and opts["no_harm_iterations"] >= 0 and 0 < opts["no_harm_ratio"] <= 1,
                f"{self.name}: options wiener_ridge > 0, no_harm_iterations >= 0, 0 < no_harm_ratio <= 1 required")
        core_opts = {k: v for k, v in ctx.options.items() if k in FXLMS_DEFAULTS}
        taps = int(opts["id_taps"])
        require(taps >= 0, f"{self.name}: option id_taps must be >= 0 (0: the design model's length), got {taps}")
        # the secondary-path length: the design model's, or id_taps (the placeholder paths are replaced per row)
        placeholder = None if taps == 0 else np.zeros((N_SENSORS, N_ACTUATORS, taps))
        if placeholder is not None:
            placeholder[:, :, 0] = np.eye(N_SENSORS)
        _, self.core = _core_from_ctx(self.name, dataclasses.replace(ctx, options=core_opts), FXLMS_DEFAULTS,
                                      placeholder, n_ref=1)
        self.options = opts
        self.n_id = max(4 * self.core.n_sec, int(round(opts["id_seconds"] * ctx.fs_hz)))
        self.seed = int(ctx.seed)
        self.fs_hz = float(ctx.fs_hz)
        self.reset(ctx.batch_size)

    def reset(self, batch_size: int) -> None:
        b = int(batch_size)
        self.core.reset(b)
        self.n = 0
        self.identified = False
        self.id_residual = np.full(b, np.nan)
        self.paths = None                                   # (B, 4, 4, N) once identified
        self.sensor_weights = None                          # (B, 4) error weights of the no-harm design
        self._ref_ms = None                                 # (B, 4) V^2: the sensors' mean squares while identifying
        self._run_ms = None                                 # (B, 4) V^2: their running mean squares in control
        self.stopped = np.zeros(b, bool)                    # rows the watchdog stopped
        self._x0 = np.zeros((b, self.n_id))
        # the probe, drawn up front; batch row r from seed (design seed + r), as evaluate seeds row r's exciter
        self._u = np.stack([self.options["probe_v"] * np.random.default_rng([self.seed + r, 0x1D]).standard_normal(
            (self.n_id, N_ACTUATORS)) for r in range(b)])
        self._y = np.zeros((b, self.n_id, N_SENSORS))

    def _identify(self) -> None:
        b, taps = self._x0.shape[0], self.core.n_sec
        paths = np.empty((b, N_SENSORS, N_ACTUATORS, taps))
        primary = np.empty((b, N_SENSORS, taps))
        for row in range(b):
            primary[row], paths[row], self.id_residual[row] = identify_paths(
                self._x0[row], self._u[row], self._y[row], taps, self.options["id_ridge"])
        self.core.reset(b)
        self.core.set_paths(paths)
        if self.options["wiener_start"]:
            self.core.w[:] = self._wiener_start(primary, paths)
        # the engine's reference history = the recorded reference, so the first drives are the filters' steady
        # state (from an empty history they would be truncated convolutions: a large start-up transient)
        for n in range(max(0, self._x0.shape[1] - self.core.reference_length), self._x0.shape[1]):
            self.core.push_reference(self._x0[:, n:n + 1])
        self.paths = paths
        self.identified = True
        self._ref_ms = np.mean(self._y[:, 4 * taps:] ** 2, axis=1)      # skip the records' start-up
        self._run_ms = self._ref_ms.copy()
        self._alpha = 1.0 - np.exp(-1.0 / (self.options["watchdog_seconds"] * self.fs_hz))
        self._limit_ms = self.options["watchdog_ratio"] ** 2 * self._ref_ms
        self._x0 = self._u = self._y = None                 # the records are not needed any more

    def _wiener_start(self, primary: np.ndarray, paths: np.ndarray) -> np.ndarray:
        """Initial filters (B, taps, 4): per row, the causal Wiener solution (``agents.bound``'s least squares,
        drives kept within the limit) on the identified model, for the reference recorded while identifying.
        NFxLMS then starts at its own fixed point instead of crawling there along the weak directions."""
        from agents.bound import limited_wiener
        from agents.linear_models import plant_responses
        from plants.fir import FIRPlant

        b, taps_c, n_sec = primary.shape[0], self.core.taps, self.core.n_sec
        model = FIRPlant(np.concatenate([primary[:, :, None, :], paths], axis=2), batch_size=b)
        d, resp = plant_responses(model, self._x0)
        start = min(self._x0.shape[1] // 2, taps_c + 2 * n_sec)
        w = np.empty((b, taps_c, N_ACTUATORS))
        self.sensor_weights = np.ones((b, N_SENSORS))
        for row in range(b):
            lam = np.ones(N_SENSORS)
            for _ in range(self.options["no_harm_iterations"] + 1):
                sw = np.sqrt(lam)
                w[row] = limited_wiener(d[row:row + 1] * sw, resp[row:row + 1] * sw, self._x0[row:row + 1], taps_c,
                                        start, self.options["wiener_ridge"], 0.95 * DRIVE_LIMIT_V)[0]
                worse = _predicted_worsening(d[row, start:], resp[row], w[row], start, self.fs_hz)
                if not (worse > self.options["no_harm_ratio"]).any():
                    break
                lam = np.where(worse > self.options["no_harm_ratio"], lam * 4.0, lam)
            self.sensor_weights[row] = lam / lam.max()
        return w

    def step(self, sensors_v, reference_v=None):
        require(reference_v is not None, f"{self.name} needs the exciter drive x0 as its reference")
        x0 = np.asarray(reference_v, dtype=np.float64).reshape(-1)
        n = self.n
        self.n += 1
        if not self.identified:
            if n > 0:
                self._y[:, n - 1] = sensors_v
            if n < self.n_id:
                self._x0[:, n] = x0
                return self._u[:, n].copy()
            self._identify()
        e = np.asarray(sensors_v, dtype=np.float64)
        self._run_ms += self._alpha * (e * e - self._run_ms)
        over = (self._run_ms > self._limit_ms).any(axis=1)
        if over.any():
            new = over & ~self.stopped
            if new.any():
                self.stopped |= new
                self.core.w[new] = 0.0
                self.core.diverged[new] = True      # the engine then neither adapts nor drives those rows
        if self.sensor_weights is not None:
            e = e * self.sensor_weights          # NFxLMS on the weighted error sum_j lam_j e_j^2
        return self.core.step(e, x0.reshape(-1, 1))

    def info(self) -> dict:
        c = self.core
        res = self.id_residual[np.isfinite(self.id_residual)]
        guard = c.diverged & ~self.stopped
        return {"diverged": bool(guard.any()), "diverged_rows": int(guard.sum()),
                "stopped_rows": int(self.stopped.sum()),
                "adapting": bool(c.adapting), "max_abs_coef": float(c.max_abs_coef),
                "identified": bool(self.identified), "id_seconds": float(self.options["id_seconds"]),
                "probe_v": float(self.options["probe_v"]),
                "id_residual_rel": float(np.median(res)) if res.size else None, "options": dict(self.options)}

    def frozen_filters(self) -> np.ndarray:
        """The current control filters (B, 4 actuators, taps): u_a(n) = sum_k f[a, k] x0(n - k)."""
        return np.transpose(self.core.filters()[:, :, 0, :], (0, 2, 1))
