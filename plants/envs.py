"""The batched TorchRL environment over any plant of the family (``make_env``).

One env step applies one sample at 1 kHz to B plants at once:

- ``action`` (B, 4): actuator drives u(n) in volts, bounded to [-2, 2] V (out-of-range finite values
  are clipped like the hardware; NaN/inf raise ``BadInput`` before the plant state is touched);
- the exciter drive x0(n) comes from the scenario (``plants.scenarios``), one realisation per row,
  redrawn at every reset of that row;
- the plant answers y(n) (B, 4) V; ``reward`` (B, 1) = -(y1(n)^2 + y2(n)^2 + y3(n)^2 + y4(n)^2) V^2;
- ``observation`` (B, 200): the last 50 sensor samples, newest first, time-major, as
  ``agents.mlp`` expects: ``obs[4*k + j]`` = sensor j+1 at lag k (after the step, lag 0 is y(n));
  at reset it holds the sensors' last 50 samples under the exciter alone (FIR plants: the episode
  starts in the exciter's steady state, actuators off; other plants start from rest, zeros).
- Episodes end by truncation after ``max_steps`` steps (default 1e5, the paper's episode); the done
  spec declares ``done``, ``terminated`` (always False: the plant never terminates) and ``truncated``.
  Partial resets arrive as the boolean ``"_reset"`` entry (B, 1).

Exciter: tonal scenarios are exact (closed form, random phases per row and reset); band noise is the
scenario's filter (4th-order Butterworth band-pass, scaled to the scenario's RMS) run as a stream
with per-row filter state, so long episodes cost O(1) per step. Option ``random_tones=K`` adds K sines
per row at frequencies drawn uniformly in the scenario's band (``tone_amp_v`` range), redrawn at reset.

Plants: ``fir``, ``fir:PATH`` and ``perturbed:*`` are stepped by the env's own float32 ``FIRPlant``
(its compiled batch kernel, ``plants.fir_kernel``; sensors are handed to torch without a copy;
``perturbed:TIER`` draws a different member per row at every reset of that row); ``ode``,
``ode-corrected`` and ``rig`` are stepped by their numpy implementation (float64).
"""
from __future__ import annotations

import types

import numpy as np
import torch
import torch.nn.functional  # noqa: F401
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from plants.errors import BadInput

HISTORY = 50
N_SENSORS = 4
N_ACTUATORS = 4
OBS_DIM = HISTORY * N_SENSORS
DRIVE_LIMIT_V = 2.0
PAPER_EPISODE_STEPS = 100_000
_CHUNK = 1024  # exciter samples generated per row at a time

_OPTIONS = {"max_steps", "random_tones", "tone_amp_v", "dtype"}


class _Exciter:
    """Streaming exciter x0 for B rows: ``next()`` -> (B,) float64 V; ``reset(mask, rng)`` redraws rows."""

    def __init__(self, scenario, batch: int, fs_hz: float, random_tones: int, tone_amp_v: tuple):
        from scipy.signal import butter

        self.scen, self.b, self.fs = scenario, batch, fs_hz
        self.k_rand = int(random_tones)
        self.tone_amp_v = tone_amp_v
        self.t = np.zeros(batch, dtype=np.int64)       # sample index within the row's episode
        n_fixed = len(scenario.tones_hz) if scenario.kind == "tones" else 0
        self.freqs = np.zeros((batch, n_fixed + self.k_rand))
        self.amps = np.zeros_like(self.freqs)
        self.phases = np.zeros_like(self.freqs)
        if scenario.kind == "band":
            from plants.scenarios import _band_rms

            self.sos = butter(4, list(scenario.band_hz), btype="bandpass", fs=fs_hz, output="sos")
            self.gain = scenario.rms_v / _band_rms(self.sos, fs_hz)
            self.zi = np.zeros((self.sos.shape[0], batch, 2))
        self.buf = np.zeros((batch, _CHUNK))
        self.pos = _CHUNK  # force a refill
        self.rng = np.random.default_rng(0)
        self._all = np.arange(batch)

    def reset(self, mask: np.ndarray, rng: np.random.Generator, n_past: int = 0) -> np.ndarray:
        """Redraw the rows in ``mask``; returns their ``n_past`` samples before the episode start
        (R, n_past) V, oldest first (the exciter was already running when the episode starts)."""
        from scipy.signal import sosfilt

        rows = np.flatnonzero(mask)
        if rows.size == 0:
            return np.zeros((0, n_past))
        self.rng = rng
        scen = self.scen
        n_fixed = len(scen.tones_hz) if scen.kind == "tones" else 0
        if n_fixed:
            self.freqs[rows, :n_fixed] = scen.tones_hz
            self.amps[rows, :n_fixed] = scen.amps_v
        if self.k_rand:
            lo, hi = scen.band_hz if scen.kind != "tones" else (min(scen.tones_hz) - 2, max(scen.tones_hz) + 2)
            self.freqs[rows, n_fixed:] = rng.uniform(lo, hi, (rows.size, self.k_rand))
            self.amps[rows, n_fixed:] = rng.uniform(*self.tone_amp_v, (rows.size, self.k_rand))
        self.phases[rows] = rng.uniform(0, 2 * np.pi, (rows.size, self.freqs.shape[1]))
        if scen.kind == "band":
            # a burn-in of 2 s of filtered noise so the filter has forgotten its zero start
            burn = int(2 * self.fs)
            zi0 = np.zeros((self.sos.shape[0], rows.size, 2))
            _, zi = sosfilt(self.sos, rng.standard_normal((rows.size, burn)), axis=-1, zi=zi0)
            self.zi[:, rows] = zi
        past = self._gen(rows, np.full(rows.size, -n_past, dtype=np.int64), n_past) if n_past else np.zeros((rows.size, 0))
        self.t[rows] = 0
        # the buffered future samples of the reset rows are stale: regenerate just those rows
        n_left = _CHUNK - self.pos
        if n_left > 0:
            self.buf[rows, self.pos:] = self._gen(rows, self.t[rows], n_left)
        return past

    def _gen(self, rows: np.ndarray, t_start: np.ndarray, n: int) -> np.ndarray:
        """The next ``n`` samples of ``rows`` (starting at per-row sample ``t_start``); advances the
        noise filter state of those rows. (len(rows), n) V."""
        from scipy.signal import chirp, sosfilt

        t = (t_start[:, None] + np.arange(n)[None, :]) / self.fs
        x = np.zeros((rows.size, n))
        if self.freqs.shape[1]:
            x += np.einsum("bk,bkn->bn", self.amps[rows],
                           np.sin(2 * np.pi * self.freqs[rows, :, None] * t[:, None, :] + self.phases[rows, :, None]))
        if self.scen.kind == "band":
            y, zi = sosfilt(self.sos, self.rng.standard_normal((rows.size, n)), axis=-1, zi=self.zi[:, rows])
            self.zi[:, rows] = zi
            x += self.gain * y
        elif self.scen.kind == "chirp":
            from plants.scenarios import CHIRP_AMP_V

            lo, hi = self.scen.band_hz
            x += CHIRP_AMP_V * chirp(t, f0=lo, t1=10.0, f1=hi, method="linear")
        return x

    def _refill(self) -> None:
        self.buf = self._gen(self._all, self.t, _CHUNK)
        self.pos = 0

    def next(self) -> np.ndarray:
        if self.pos >= _CHUNK:
            self._refill()
        x = self.buf[:, self.pos]
        self.pos += 1
        self.t += 1
        return x


class VibrationEnv(EnvBase):
    """Batched active-vibration-control environment (see the module docstring).

    Args:
        plant: a plant name (``plants.registry``).
        batch_size: B, plants stepped together.
        scenario: exciter scenario name (``plants.scenarios``).
        seed: seeds the exciter realisations, perturbed members and sensor noise.
        max_steps: episode length in steps (samples at 1 kHz); truncation.
        random_tones: K extra random in-band sines per row (0: the scenario only, as the paper).
        tone_amp_v: (lo, hi) V amplitude range of the random tones.
    """

    batch_locked = True

    def __init__(self, plant: str = "fir", batch_size: int = 1, scenario: str = "noise", seed: int = 0,
                 max_steps: int = PAPER_EPISODE_STEPS, random_tones: int = 0, tone_amp_v=(0.05, 0.4),
                 dtype=torch.float32):
        from plants.registry import make_plant, parse_plant_name
        from plants.scenarios import make_scenario

        if int(batch_size) < 1:
            raise BadInput(f"batch_size must be >= 1, got {batch_size}")
        if int(max_steps) < 1:
            raise BadInput(f"max_steps must be >= 1, got {max_steps}")
        if int(random_tones) < 0:
            raise BadInput(f"random_tones must be >= 0, got {random_tones}")
        b = int(batch_size)
        super().__init__(batch_size=torch.Size([b]), device="cpu")
        # mutable per-step state lives in a plain namespace: EnvBase.__setattr__ is slow
        self._s = types.SimpleNamespace()
        self.plant_name, self.scenario_name = plant, scenario
        self.max_steps = int(max_steps)
        self.kind, self._plant_args = parse_plant_name(plant)
        self.scenario = make_scenario(scenario)
        self.plant = make_plant(plant, batch_size=b, seed=seed)
        self.fs_hz = float(self.plant.fs_hz)
        self._dtype = dtype
        self._b = b
        self._is_fir = hasattr(self.plant, "weights") and hasattr(self.plant, "taps")
        self._redraw_members = self.kind == "perturbed" and self._plant_args.get("seed") is None
        if self._is_fir:
            from plants.fir import FIRPlant

            self._taps = int(self.plant.taps)
            w = np.asarray(self.plant.weights)
            if self._redraw_members and w.ndim == 3:
                w = np.repeat(w[None], b, axis=0)
            # the env's own float32 (or float64) copy of the plant; its compiled batch kernel steps it
            self._fir = FIRPlant(w, batch_size=b if w.ndim == 3 else None,
                                 dtype=np.float64 if dtype == torch.float64 else np.float32, name=self.plant.name)
            self._drive = np.zeros((b, 5), dtype=self._fir.dtype)
        self._exc = _Exciter(self.scenario, b, self.fs_hz, random_tones, tuple(tone_amp_v))
        # per-step state in numpy (cheaper small ops than torch); a returned tensor shares memory with
        # the array it came from, so these arrays are replaced, never written in place, once returned
        self._np_dtype = np.float64 if dtype == torch.float64 else np.float32
        self._s.obs = np.zeros((b, OBS_DIM), dtype=self._np_dtype)
        self._s.steps = np.zeros((b, 1), dtype=np.int64)
        if not self._is_fir:
            self._drive = np.zeros((b, 5))
        self._make_specs()
        self.set_seed(seed)

    # -- specs ------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        b, dt = self.batch_size, self._dtype
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*b, OBS_DIM), dtype=dt),
            step_count=Bounded(low=0, high=self.max_steps, shape=(*b, 1), dtype=torch.int64),
            shape=b)
        self.action_spec = Bounded(low=-DRIVE_LIMIT_V, high=DRIVE_LIMIT_V, shape=(*b, N_ACTUATORS), dtype=dt)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=dt)
        self.done_spec = Composite(
            done=Bounded(low=0, high=1, shape=(*b, 1), dtype=torch.bool),
            terminated=Bounded(low=0, high=1, shape=(*b, 1), dtype=torch.bool),
            truncated=Bounded(low=0, high=1, shape=(*b, 1), dtype=torch.bool),
            shape=b)

    # -- plant ------------------------------------------------------------------------------
    def _redraw(self, rows: np.ndarray) -> None:
        """perturbed:TIER: a fresh member for each row in ``rows`` (member seeds drawn from the env rng)."""
        from plants.fir import load_fir_plant
        from plants.perturb import perturb_weights

        if not hasattr(self, "_nominal"):
            self._nominal = load_fir_plant().weights
        tier = self._plant_args["tier"]
        seeds = self._rng.integers(0, 2**31 - 1, rows.size)
        members = np.stack([perturb_weights(self._nominal, tier, int(sd)) for sd in seeds])
        self._fir.set_rows(rows, weights=members)

    def _preroll(self, rows: np.ndarray, x0_past: np.ndarray) -> None:
        """FIR rows start in the steady state of the running exciter (actuators off so far): the drive
        history holds the exciter's last N samples and the observation the sensors' last 50 samples.
        ``x0_past``: (R, N + 50) V, oldest first. (A start from rest would put a step into the model,
        whose out-of-band gain of up to ~80 V/V turns it into a 0.5 V transient.)"""
        from numpy.lib.stride_tricks import sliding_window_view

        n, h = self._taps, HISTORY
        w0 = self._fir.weights[..., 0, :]  # exciter taps (4, N) or (B, 4, N)
        w0 = np.broadcast_to(w0, (rows.size, *w0.shape)) if w0.ndim == 2 else w0[rows]
        sw = sliding_window_view(x0_past, n, axis=1)[:, 1:]  # (R, H, N): windows ending at the last H samples
        y = np.einsum("rsi,roi->rso", sw, w0[:, :, ::-1])  # (R, H, 4), oldest first
        self._s.obs[rows] = y[:, ::-1].reshape(rows.size, h * 4)
        hist = np.zeros((rows.size, n * 5))
        hist[:, 0::5] = x0_past[:, ::-1][:, :n]  # x0 at lags 0..N-1, newest first; actuators off
        self._fir.set_rows(rows, window=hist)

    def _plant_step(self, drive: np.ndarray) -> np.ndarray:
        """drive (B, 5) V -> sensors (B, 4) V (a new array of the env's dtype)."""
        if self._is_fir:
            return self._fir.step(drive)
        return np.asarray(self.plant.step(drive.astype(np.float64, copy=False)), dtype=self._np_dtype)

    def _td(self, entries: dict) -> TensorDictBase:
        # TensorDict._new_unsafe skips per-entry validation (shapes are right by construction), as
        # torchrl's own GymLikeEnv does; on the env's device, EnvBase's .to(device) is then a no-op
        return TensorDict._new_unsafe({k: torch.from_numpy(v) for k, v in entries.items()},
                                      batch_size=self.batch_size, device=self.device)

    # -- EnvBase ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask_t = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask_t = tensordict.get("_reset").reshape(self._b)
        mask = np.ones(self._b, bool) if mask_t is None else mask_t.numpy().astype(bool)
        rows = np.flatnonzero(mask)
        if rows.size:
            self._s.obs = self._s.obs.copy()  # the last step's observation was handed out: copy on write
            self._s.steps = self._s.steps.copy()
            self._s.steps[rows] = 0
            if self._is_fir:
                if self._redraw_members:
                    self._redraw(rows)
                self._preroll(rows, self._exc.reset(mask, self._rng, self._taps + HISTORY))
            else:
                self.plant.reset(mask)
                self._exc.reset(mask, self._rng)
                self._s.obs[rows] = 0
        false = np.zeros((self._b, 1), dtype=bool)
        return self._td({"observation": self._s.obs.copy(), "step_count": self._s.steps.copy(),
                         "done": false, "terminated": false.copy(), "truncated": false.copy()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        act = tensordict.get("action")
        if act.shape != (self._b, N_ACTUATORS):
            raise BadInput(f"action must have shape ({self._b}, {N_ACTUATORS}), got {tuple(act.shape)}")
        a = act.detach().numpy()
        if not np.isfinite(a).all():
            bad = int(np.flatnonzero(~np.isfinite(a).all(-1))[0])
            raise BadInput(f"action holds NaN or inf (batch row {bad}); the plant state was left untouched")
        drive = self._drive
        drive[:, 0] = self._exc.next()
        np.clip(a, -DRIVE_LIMIT_V, DRIVE_LIMIT_V, out=drive[:, 1:])
        y = self._plant_step(drive)
        obs = np.empty_like(self._s.obs)
        obs[:, :N_SENSORS] = y
        obs[:, N_SENSORS:] = self._s.obs[:, :-N_SENSORS]
        self._s.obs = obs
        reward = np.einsum("bi,bi->b", y, y)[:, None]
        np.negative(reward, out=reward)
        steps = self._s.steps + 1
        self._s.steps = steps
        trunc = steps >= self.max_steps
        return self._td({"observation": obs, "step_count": steps, "reward": reward,
                         "done": trunc, "terminated": np.zeros_like(trunc), "truncated": trunc.copy()})

    def _set_seed(self, seed: int | None):
        seed = 0 if seed is None else int(seed)
        self._seed = seed
        self._rng = np.random.default_rng([seed, 0xE27])
        self.plant.manual_seed(seed)
        # a fresh episode everywhere: new exciter realisations (and members for perturbed:TIER)
        if hasattr(self, "_exc"):
            self._reset(None)
        return seed

    def exciter_info(self) -> dict:
        """Frequencies (Hz) and amplitudes (V) of the tones currently driving each row."""
        return {"freqs_hz": self._exc.freqs.copy(), "amps_v": self._exc.amps.copy()}


def make_env(plant: str = "fir", batch_size: int = 1, scenario: str = "noise", seed: int = 0,
             **options) -> VibrationEnv:
    """The batched TorchRL environment (contract entry point). Options: ``max_steps`` (episode
    length, default 1e5), ``random_tones`` (K extra random in-band sines per row), ``tone_amp_v``
    ((lo, hi) V), ``dtype`` (torch dtype, default float32). Unknown options raise ``BadInput``."""
    unknown = set(options) - _OPTIONS
    if unknown:
        raise BadInput(f"make_env: unknown option(s) {', '.join(sorted(unknown))}; accepted: {', '.join(sorted(_OPTIONS))}")
    return VibrationEnv(plant, batch_size, scenario, seed, **options)
