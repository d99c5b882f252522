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
  It is a window into a ring buffer (rows contiguous, row stride 4 * (RING_SLACK + 50) values, so
  the tensor is not ``is_contiguous()``; ``clone()`` gives a compact copy); the env never writes
  into a window it has handed out, so kept observations stay valid without copies.
- Episodes end by truncation after ``max_steps`` steps (default 1e5, the paper's episode); the done
  spec declares ``done``, ``terminated`` (always False: the plant never terminates) and ``truncated``.
  Partial resets arrive as the boolean ``"_reset"`` entry (B, 1).

Exciter: tonal scenarios are exact (closed form, random phases per row and reset); band noise is the
scenario's filter (4th-order Butterworth band-pass, scaled to the scenario's RMS) run as a stream
with per-row filter state, so long episodes cost O(1) per step. Option ``random_tones=K`` adds K sines
per row at frequencies drawn uniformly in the scenario's band (``tone_amp_v`` range), redrawn at reset.
Option ``exciter_groups=G`` (common random numbers): G realisations instead of B, rows ``r`` with the same
``r // (B // G)`` share one (``VibrationEnv.exciter_group``); a group's realisation is redrawn when all its
rows reset together, and a row reset alone rejoins its group's running exciter (FIR plants: in its
steady state, from the group's last samples).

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
_GEN_ROWS = 64  # exciter rows generated together
RING_SLACK = 128  # observation ring: steps between two fresh buffers (see ``VibrationEnv._obs_push``)

_OPTIONS = {"max_steps", "random_tones", "tone_amp_v", "dtype", "sensor_noise_v", "exciter_groups"}


def _kernels():
    """The step's two compiled passes (numba, imported on first use; serial, no fastmath: the same
    arithmetic as numpy's clip, square and sum)."""
    global _check_clip, _push_reward
    if "_push_reward" in globals():
        return _check_clip, _push_reward
    import numba

    @numba.njit(cache=True, nogil=True)
    def _check_clip(a, drive_t, limit_v):  # pragma: no cover - compiled
        """a (B, 4) actions -> drive_t[1:] (4, B) clipped to +-limit_v; returns the first row holding a
        non-finite value (drive_t untouched then), or -1."""
        for b in range(a.shape[0]):
            for j in range(a.shape[1]):
                if not np.isfinite(a[b, j]):
                    return b
        for b in range(a.shape[0]):
            for j in range(a.shape[1]):
                drive_t[1 + j, b] = min(max(a[b, j], -limit_v), limit_v)
        return -1

    @numba.njit(cache=True, nogil=True)
    def _push_reward(y, ring, col, reward):  # pragma: no cover - compiled
        """y (B, 4) -> ring[:, col:col + 4] (the observation's new lag 0) and reward[:, 0] = -sum_j y_j^2."""
        for b in range(y.shape[0]):
            x = y[b, 0]
            ring[b, col] = x
            r = x * x                      # in y's precision, in numpy's order: ((y1^2 + y2^2) + y3^2) + y4^2
            for j in range(1, y.shape[1]):
                x = y[b, j]
                ring[b, col + j] = x
                r += x * x
            reward[b, 0] = -r
        return 0

    return _check_clip, _push_reward


class _Exciter:
    """Streaming exciter x0 for B rows: ``next()`` -> (B,) float64 V; ``reset(mask, rng)`` redraws rows."""

    def __init__(self, scenario, batch: int, fs_hz: float, random_tones: int, tone_amp_v: tuple):
        from scipy.signal import butter

        self.scen, self.b, self.fs = scenario, batch, fs_hz
        self.k_rand = int(random_tones)
        self.tone_amp_v = tone_amp_v
        self.t = np.full(batch, -_CHUNK, dtype=np.int64)  # per row: episode sample index of buffer row 0
        n_fixed = len(scenario.tones_hz) if scenario.kind == "tones" else 0
        self.freqs = np.zeros((batch, n_fixed + self.k_rand))
        self.amps = np.zeros_like(self.freqs)
        self.phases = np.zeros_like(self.freqs)
        if scenario.kind == "band":
            from plants.scenarios import _band_rms

            self.sos = butter(4, list(scenario.band_hz), btype="bandpass", fs=fs_hz, output="sos")
            self.gain = scenario.rms_v / _band_rms(self.sos, fs_hz)
            self.zi = np.zeros((self.sos.shape[0], batch, 2))
        self.buf = np.zeros((_CHUNK, batch))  # time-major: next() reads one contiguous row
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
        past = (self._gen(rows, np.full(rows.size, -n_past, dtype=np.int64), n_past).T if n_past
                else np.zeros((rows.size, 0)))
        self.t[rows] = -self.pos  # the next sample (buffer row pos) is the episode's sample 0
        # the buffered future samples of the reset rows are stale: regenerate just those rows
        n_left = _CHUNK - self.pos
        if n_left > 0:
            self.buf[self.pos:, rows] = self._gen(rows, np.zeros(rows.size, dtype=np.int64), n_left)
        return past

    def _gen(self, rows: np.ndarray, t_start: np.ndarray, n: int, out: np.ndarray | None = None) -> np.ndarray:
        """The next ``n`` samples of ``rows`` (starting at per-row sample ``t_start``); advances the
        noise filter state of those rows. (n, len(rows)) V, time-major, written into ``out`` if given.
        Made in blocks of ``_GEN_ROWS`` rows, which keeps the temporaries in cache; the generator
        fills row by row, so the draws are the same, in the same order, as for all rows at once."""
        out = np.empty((n, rows.size)) if out is None else out
        for r in range(0, rows.size, _GEN_ROWS):
            blk = slice(r, r + _GEN_ROWS)
            self._gen_rows(rows[blk], t_start[blk], n, out[:, blk])
        return out

    def _gen_rows(self, rows: np.ndarray, t_start: np.ndarray, n: int, out: np.ndarray) -> None:
        """``_gen`` for one block of rows into ``out`` (n, len(rows)) V."""
        from scipy.signal import chirp

        if self.freqs.shape[1] or self.scen.kind == "chirp":
            t = (t_start[:, None] + np.arange(n)[None, :]) / self.fs
        if self.scen.kind == "band":
            self._band(rows, self.rng.standard_normal((rows.size, n)), out)
        elif self.scen.kind == "chirp":
            from plants.scenarios import CHIRP_AMP_V

            lo, hi = self.scen.band_hz
            out[...] = (CHIRP_AMP_V * chirp(t, f0=lo, t1=10.0, f1=hi, method="linear")).T
        else:
            out[...] = 0
        if self.freqs.shape[1]:
            out += np.einsum("bk,bkn->nb", self.amps[rows],
                             np.sin(2 * np.pi * self.freqs[rows, :, None] * t[:, None, :] + self.phases[rows, :, None]))

    def _band(self, rows: np.ndarray, w: np.ndarray, out: np.ndarray) -> None:
        """The band-pass filter run over white noise ``w`` (R, n) from the filter state of ``rows``,
        scaled to the scenario's RMS, into ``out`` (n, R) V; advances that state."""
        from scipy.signal import sosfilt

        y, zi = sosfilt(self.sos, w, axis=-1, zi=self.zi[:, rows])
        self.zi[:, rows] = zi
        y *= self.gain
        out[...] = y.T

    def _refill(self) -> None:
        self.t += self.pos
        self._gen(self._all, self.t, _CHUNK, out=self.buf)  # in place: next() hands out no lasting view
        self.pos = 0

    def next(self) -> np.ndarray:
        """The exciter drive x0(n) of every row, (B,) float64 V (a view: read it before the next call)."""
        if self.pos >= _CHUNK:
            self._refill()
        x = self.buf[self.pos]
        self.pos += 1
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
        sensor_noise_v: RMS (V) of white measurement noise added to what the agent sees and is
            rewarded on (0: none, the default). It never enters the plant; through a feedback loop it
            does, so a lightly damped loop pole anywhere in 0-500 Hz shows in the reward.
        exciter_groups: G > 0 drives the B rows with G exciter realisations, B / G rows each (common
            random numbers: rows of a group differ only by what the controller did; they share
            ``sensor_noise_v`` too, but not the rig emulator's own sensor noise); 0, the default,
            gives every row its own.
    """

    batch_locked = True

    def __init__(self, plant: str = "fir", batch_size: int = 1, scenario: str = "noise", seed: int = 0,
                 max_steps: int = PAPER_EPISODE_STEPS, random_tones: int = 0, tone_amp_v=(0.05, 0.4),
                 dtype=torch.float32, sensor_noise_v: float = 0.0, exciter_groups: int = 0):
        from plants.registry import make_plant, parse_plant_name
        from plants.scenarios import make_scenario

        if int(batch_size) < 1:
            raise BadInput(f"batch_size must be >= 1, got {batch_size}")
        if int(max_steps) < 1:
            raise BadInput(f"max_steps must be >= 1, got {max_steps}")
        if int(random_tones) < 0:
            raise BadInput(f"random_tones must be >= 0, got {random_tones}")
        if not (np.isfinite(sensor_noise_v) and sensor_noise_v >= 0):
            raise BadInput(f"sensor_noise_v must be a finite RMS >= 0 V, got {sensor_noise_v}")
        self.sensor_noise_v = float(sensor_noise_v)
        b = int(batch_size)
        g = int(exciter_groups)
        if g < 0 or g > b or (g and b % g):
            raise BadInput(f"exciter_groups must be 0 or a divisor of batch_size {b}, got {exciter_groups}")
        self._groups = g
        self.exciter_group = np.arange(b) // (b // g) if g else np.arange(b)
        """(B,) int: the exciter realisation each row is driven by."""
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
            self._drive_t = np.zeros((5, b), dtype=self._fir.dtype)
        self._exc = _Exciter(self.scenario, g or b, self.fs_hz, random_tones, tuple(tone_amp_v))
        # FIR rows reset alone start in their group's steady state: each group's last taps + 50 samples,
        # a ring (oldest at _gpos); other plants start from rest and need none
        self._ghist = np.zeros((g, self._taps + HISTORY)) if g and self._is_fir else None
        self._gpos = 0
        # per-step state in numpy (cheaper small ops than torch); a returned tensor shares memory with
        # the array it came from, so no entry that was handed out is ever written again
        self._np_dtype = np.float64 if dtype == torch.float64 else np.float32
        self._s.ring = np.zeros((b, 4 * (RING_SLACK + HISTORY)), dtype=self._np_dtype)
        self._s.p = RING_SLACK  # the window (the observation) is ring[:, 4p : 4p + 200]
        self._s.obs = self._s.ring[:, 4 * RING_SLACK:]
        self._s.steps = np.zeros((b, 1), dtype=np.int64)
        self._s.max_count = 0  # max(steps): no row can truncate while max_count + 1 < max_steps
        self._s.done_t = self._s.done_np = None  # the last step's done (torch, numpy; shared memory)
        if not self._is_fir:
            self._drive_t = np.zeros((5, b))
        # the drives are kept input-major, (5, B) = x0..x4 by row: the action is clipped into one
        # contiguous block and the FIR history takes the (B, 5) view ``.T`` as one contiguous copy;
        # the compiled kernel (large B) reads (B, 5) row-major
        from plants.fir_kernel import BlockedHistory

        self._drive_c = self._is_fir and isinstance(getattr(self._fir, "_hist", None), BlockedHistory)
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

    # -- observation ring ---------------------------------------------------------------------
    # The observation rows are windows into ``ring`` (B, 4 * (RING_SLACK + 50)): the newest sample
    # goes just left of the current window and the window moves left by one sample, so a step writes
    # 4 values per row instead of shifting 200. Nothing a window handed out covers is ever written
    # again: the step writes left of every window handed out so far, and when the window reaches
    # column 0 (every RING_SLACK steps) or rows are reset, the window continues in a fresh ring.
    def _obs_fresh(self) -> None:
        """Continue in a new ring whose window (at its right end) is a copy of the current one."""
        ring = np.empty_like(self._s.ring)
        ring[:, 4 * RING_SLACK:] = self._s.obs
        self._s.ring, self._s.p = ring, RING_SLACK
        self._s.obs = ring[:, 4 * RING_SLACK:]

    def _obs_slot(self) -> int:
        """Move the observation window one sample on (a fresh buffer every RING_SLACK steps, so windows
        handed out are never written again); returns the ring column of the new lag 0 (4 values to write)."""
        p = self._s.p
        if p == 0:
            ring = np.empty_like(self._s.ring)
            ring[:, 4 * (RING_SLACK + 1):] = self._s.obs[:, :-N_SENSORS]
            self._s.ring = ring
            p = RING_SLACK + 1
        p -= 1
        self._s.p = p
        self._s.obs = self._s.ring[:, 4 * p:4 * p + OBS_DIM]
        return 4 * p

    def _obs_push(self, y: np.ndarray) -> np.ndarray:
        """Shift the sensors y(n) (B, 4) in as lag 0; returns the new observation (B, 200), a view."""
        col = self._obs_slot()
        self._s.ring[:, col:col + N_SENSORS] = y
        return self._s.obs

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

    def _exciter_reset(self, mask: np.ndarray, n_past: int) -> np.ndarray:
        """Redraw the exciter of the rows in ``mask`` (B,) bool; their last ``n_past`` samples before
        the episode start, (R, n_past) V, oldest first. With groups, only groups whose rows all reset
        are redrawn; the others' rows get their group's running samples."""
        if not self._groups:
            return self._exc.reset(mask, self._rng, n_past)
        gmask = mask.reshape(self._groups, -1).all(1)
        if self._ghist is None:
            self._exc.reset(gmask, self._rng)
            return np.zeros((int(mask.sum()), 0))
        past_g = self._exc.reset(gmask, self._rng, self._ghist.shape[1])
        if gmask.any():   # the ring is read from _gpos on: store the new past so that it reads in order
            self._ghist[gmask] = np.roll(past_g, self._gpos, axis=1)
        ordered = np.roll(self._ghist, -self._gpos, axis=1)[:, self._ghist.shape[1] - n_past:]
        return ordered[self.exciter_group[mask]]

    def _plant_step(self, drive: np.ndarray) -> np.ndarray:
        """drive (B, 5) V (any memory layout) -> sensors (B, 4) V (a new array of the env's dtype)."""
        if self._is_fir:
            return self._fir.step(np.ascontiguousarray(drive) if self._drive_c else drive)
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
            self._obs_fresh()  # the last step's observation was handed out: copy on write
            self._s.steps = self._s.steps.copy()
            self._s.steps[rows] = 0
            self._s.max_count = int(self._s.steps.max())
            if self._is_fir:
                if self._redraw_members:
                    self._redraw(rows)
                self._preroll(rows, self._exciter_reset(mask, self._taps + HISTORY))
            else:
                self.plant.reset(mask)
                self._exciter_reset(mask, 0)
                self._s.obs[rows] = 0
        false = np.zeros((self._b, 1), dtype=bool)
        return self._td({"observation": self._s.obs, "step_count": self._s.steps.copy(),
                         "done": false, "terminated": false.copy(), "truncated": false.copy()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        act = tensordict.get("action")
        if act.shape != (self._b, N_ACTUATORS):
            raise BadInput(f"action must have shape ({self._b}, {N_ACTUATORS}), got {tuple(act.shape)}")
        a = (act.detach() if act.requires_grad else act).numpy()
        check_clip, push_reward = _kernels()
        drive_t = self._drive_t
        bad = check_clip(a, drive_t, DRIVE_LIMIT_V)      # the drives' rows 1..4, clipped like the hardware
        if bad >= 0:
            raise BadInput(f"action holds NaN or inf (batch row {bad}); the plant state was left untouched")
        if self._groups:
            x0 = self._exc.next()
            if self._ghist is not None:
                self._ghist[:, self._gpos] = x0
                self._gpos = (self._gpos + 1) % self._ghist.shape[1]
            drive_t[0] = x0[self.exciter_group]
        else:
            drive_t[0] = self._exc.next()
        y = self._plant_step(drive_t.T)
        if self.sensor_noise_v:   # with exciter groups the rows of a group share their noise too
            shape = (self._groups, y.shape[1]) if self._groups else y.shape
            noise = self._noise_rng.standard_normal(shape, dtype=y.dtype)
            y = y + (noise[self.exciter_group] if self._groups else noise) * y.dtype.type(self.sensor_noise_v)
        col = self._obs_slot()
        reward = np.empty((self._b, 1), dtype=y.dtype)
        push_reward(y, self._s.ring, col, reward)       # lag 0 of the observation, and the reward
        obs = self._s.obs
        steps = self._s.steps + 1
        self._s.steps = steps
        flags = np.zeros((3, self._b, 1), dtype=bool)  # done, terminated (always False), truncated
        done = flags[0]
        self._s.max_count += 1
        if self._s.max_count >= self.max_steps:  # some row may have reached max_steps
            np.greater_equal(steps, self.max_steps, out=done)
            flags[2] = done
        done_t = self._s.done_t = torch.from_numpy(done)
        self._s.done_np = done
        return TensorDict._new_unsafe(
            {"observation": torch.from_numpy(obs), "step_count": torch.from_numpy(steps),
             "reward": torch.from_numpy(reward), "done": done_t, "terminated": torch.from_numpy(flags[1]),
             "truncated": torch.from_numpy(flags[2])},
            batch_size=self.batch_size, device=self.device)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        """EnvBase's post-step pass reshapes the reward to (B, 1) and adds missing done keys; ``_step``
        returns exactly that already (``test_step_output_needs_no_post_processing``), so the pass is
        skipped unless ``run_type_checks`` asks for EnvBase's dtype checks."""
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def any_done(self, tensordict: TensorDictBase) -> bool:
        """EnvBase's ``any_done`` with a shortcut: when ``"done"`` is the very tensor the last step
        returned, its numpy memory is counted directly (a torch reduction costs ~5 us more)."""
        done = tensordict.get("done", None)
        if done is not None and done is self._s.done_t and not np.count_nonzero(self._s.done_np):
            return False
        return super().any_done(tensordict)

    def _set_seed(self, seed: int | None):
        seed = 0 if seed is None else int(seed)
        self._seed = seed
        self._rng = np.random.default_rng([seed, 0xE27])
        self._noise_rng = np.random.default_rng([seed, 0x5E5])   # its own stream: noise leaves the exciter unchanged
        self.plant.manual_seed(seed)
        # a fresh episode everywhere: new exciter realisations (and members for perturbed:TIER)
        if hasattr(self, "_exc"):
            self._reset(None)
        return seed

    def exciter_info(self) -> dict:
        """Frequencies (Hz) and amplitudes (V) of the tones currently driving each row."""
        grp = self.exciter_group if self._groups else slice(None)
        return {"freqs_hz": self._exc.freqs[grp].copy(), "amps_v": self._exc.amps[grp].copy()}


def make_env(plant: str = "fir", batch_size: int = 1, scenario: str = "noise", seed: int = 0,
             **options) -> VibrationEnv:
    """The batched TorchRL environment (contract entry point). Options: ``max_steps`` (episode
    length, default 1e5), ``random_tones`` (K extra random in-band sines per row), ``tone_amp_v``
    ((lo, hi) V), ``dtype`` (torch dtype, default float32), ``sensor_noise_v`` (white measurement noise,
    RMS V, default 0), ``exciter_groups`` (G shared exciter realisations, default 0: one per row).
    Unknown options raise ``BadInput``."""
    unknown = set(options) - _OPTIONS
    if unknown:
        raise BadInput(f"make_env: unknown option(s) {', '.join(sorted(unknown))}; accepted: {', '.join(sorted(_OPTIONS))}")
    return VibrationEnv(plant, batch_size, scenario, seed, **options)
