"""Single-plant Gymnasium environments over the plant family (``avcbench/FIR-v0``, ``ODE-v0``,
``Rig-v0``, ``Perturbed-v0``; registered on ``import plants``).

One env step applies one sample at 1 kHz to one plant:

- ``action`` Box(4,) float32: actuator drives u(n) in volts, [-2, 2] V (finite values outside are
  clipped like the hardware; NaN/inf raise ``BadInput`` before the plant state is touched);
- the exciter drive x0(n) comes from a scenario of ``plants.scenarios`` (default ``noise``, the
  50-60 Hz training signal), one realisation per episode drawn from the env's seed;
- the plant answers y(n) (4,) V; ``reward`` = -(y1(n)^2 + y2(n)^2 + y3(n)^2 + y4(n)^2) V^2;
- ``observation`` Box(200,) float32: the last 50 sensor samples, newest first, time-major, as
  ``agents.mlp`` expects: ``obs[4*k + j]`` = sensor j+1 at lag k (after the step, lag 0 is y(n));
  zeros at reset;
- episodes end by truncation after ``episode_steps`` steps (never by termination: the plant has no
  terminal state). ``info`` holds ``exciter_v`` (x0(n)) and ``sensors_v`` (y(n), float64).

Seeding: ``reset(seed=s)`` seeds ``self.np_random``; each episode draws from it the exciter seed, the
plant's sensor-noise seed (``rig``) and, for ``perturbed:TIER`` without a member seed, the member.
The TorchRL batched environment is ``plants.envs.make_env``; this module needs no TorchRL.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from plants.errors import BadInput

HISTORY = 50
N_SENSORS = 4
N_ACTUATORS = 4
OBS_DIM = HISTORY * N_SENSORS
DRIVE_LIMIT_V = 2.0
DEFAULT_EPISODE_STEPS = 1000  # 1 s at 1 kHz; the paper's training episodes were 1e5 samples

class VibrationEnv(gym.Env):
    """One plant of the family in closed loop with an agent (see the module docstring).

    plant: a ``--plant`` name (``fir``, ``fir:PATH``, ``ode``, ``ode-corrected``, ``rig``,
        ``perturbed:TIER:SEED`` one member, ``perturbed:TIER`` a new member every episode).
    scenario: the exciter scenario (``noise``, ``sim1``, ``tones:...``, ...).
    episode_steps: samples per episode before truncation (>= 1).
    """

    metadata = {"render_modes": []}

    def __init__(self, plant: str = "fir", scenario: str = "noise", episode_steps: int = DEFAULT_EPISODE_STEPS,
                 render_mode: str | None = None):
        from plants.registry import make_plant, parse_plant_name
        from plants.scenarios import make_scenario

        if render_mode is not None:
            raise BadInput(f"render_mode {render_mode!r}: this environment does not render (use bench.plots)")
        if int(episode_steps) < 1:
            raise BadInput(f"episode_steps must be >= 1, got {episode_steps}")
        self.plant_name = str(plant)
        self.scenario = make_scenario(scenario)
        self.episode_steps = int(episode_steps)
        kind, args = parse_plant_name(self.plant_name)
        self._member_per_episode = kind == "perturbed" and args["seed"] is None
        self._tier = args.get("tier")
        if self._member_per_episode:
            from plants.fir import load_fir_plant

            self._nominal = load_fir_plant().weights
            self.plant = self._new_member(0)
        else:
            self.plant = make_plant(self.plant_name, batch_size=1, seed=0)
        self.fs_hz = float(self.plant.fs_hz)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(-DRIVE_LIMIT_V, DRIVE_LIMIT_V, shape=(N_ACTUATORS,), dtype=np.float32)
        self._hist = np.zeros((HISTORY, N_SENSORS))   # row k: sensors at lag k (newest first)
        self._x0 = np.zeros(self.episode_steps)
        self._drive = np.zeros((1, 5))
        self._n = 0

    def _new_member(self, member_seed: int):
        from plants.fir import FIRPlant
        from plants.perturb import perturb_weights

        w = perturb_weights(self._nominal, self._tier, int(member_seed))
        return FIRPlant(w, batch_size=1, name=f"perturbed:{self._tier}:{int(member_seed)}")

    def _obs(self) -> np.ndarray:
        return self._hist.reshape(OBS_DIM).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            raise BadInput(f"reset options not understood: {sorted(options)}")
        exciter_seed, noise_seed, member_seed = (int(s) for s in self.np_random.integers(0, 2**31 - 1, size=3))
        if self._member_per_episode:
            self.plant = self._new_member(member_seed)
        self.plant.reset()
        self.plant.manual_seed(noise_seed)
        self._x0 = self.scenario.drive(self.episode_steps, self.fs_hz, seed=exciter_seed, batch=1)[0]
        self._hist[:] = 0
        self._n = 0
        return self._obs(), {"plant": self.plant.name, "exciter_seed": exciter_seed}

    def step(self, action):
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (N_ACTUATORS,):
            try:
                u = u.reshape(N_ACTUATORS)
            except ValueError:
                raise BadInput(f"action must have 4 values (drives x1..x4 in V), got shape {np.shape(action)}") from None
        if not np.all(np.isfinite(u)):
            raise BadInput(f"action holds NaN or inf: {u.tolist()} (drives must be finite volts)")
        if self._n >= self.episode_steps:
            raise BadInput("step() after the episode was truncated: call reset() first")
        x0 = self._x0[self._n]
        self._drive[0, 0] = x0
        self._drive[0, 1:] = np.clip(u, -DRIVE_LIMIT_V, DRIVE_LIMIT_V)
        y = np.asarray(self.plant.step(self._drive), dtype=np.float64)[0]
        self._hist[1:] = self._hist[:-1]
        self._hist[0] = y
        self._n += 1
        reward = -float(y @ y)
        truncated = self._n >= self.episode_steps
        return self._obs(), reward, False, truncated, {"exciter_v": float(x0), "sensors_v": y.copy()}
