"""Shared pieces of the RL agents (ddpg, td3, sac, ppo): configuration, builders, the batched
collection step, in-band exploration noise, a quick sim1 evaluator, checkpoints and learning curves.

Layout follows TorchRL's sota-implementations: a config dataclass holds every number (``CommonConfig``
here, extended per agent), builders construct the pieces from it, and each agent file wires them in
a short, straight loop.

Why the choices below (measured on the shipped ``fir`` plant):
- The identified FIR model is trusted only in 50-60 Hz; outside it its gain from actuator to sensor
  is 2-20 V/V at 80-500 Hz and 6-21 V/V below 30 Hz, against 0.1-0.4 V/V in band. White exploration
  noise of 0.1 V therefore shakes the sensors by ~0.5-1 V, ten times the vibration the agent should
  remove, and drowns the reward. Exploration noise is band-limited to ``explore_band_hz`` instead
  (``BandNoise``), and stochastic policies (SAC, PPO) start and stay at a small standard deviation.
- Observations are scaled by ``obs_scale`` (sensor RMS ~0.1 V -> ~1) inside ``ActorMLP``; rewards
  are divided by the uncontrolled mean squared sensor sum (``reward_scale`` = "auto") so the
  uncontrolled plant earns about -1 per step.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from agents.mlp import HISTORY, OBS_DIM, ActorMLP, FrozenForward
from plants.errors import BadInput
from plants.machine import machine_info
from plants.scenarios import PAPER_SIM1_PEAK_RED_PCT, PAPER_SIM1_RMS_RED_PCT

N_ACT = 4
CKPT_FORMAT = "avcbench-train-ckpt-v1"


# -- configuration ------------------------------------------------------------------------------
@dataclass
class CommonConfig:
    """Settings every agent shares. Each field is one number of the experiment."""

    plant: str = "fir"
    """Plant trained on (any plant name; ``perturbed:TIER`` = a different member per row, redrawn at reset)."""
    scenario: str = "noise"
    """Exciter during training (the paper: 50-60 Hz narrow-band noise)."""
    random_tones: int = 0
    """Extra random in-band sines per env row (0 = the paper's noise only)."""
    train_sensor_noise_v: float = 0.0
    """RMS (V) of white measurement noise on the training env's sensors (observation and reward; 0 =
    none, the paper's FIR simulation). Feedback passes it on at every frequency, so a loop that drifts
    towards instability out of the 50-60 Hz band costs reward there (see the policies README)."""
    exciter_groups: int = 0
    """Common random numbers in training: the ``num_envs`` rows share G exciter realisations,
    ``num_envs / G`` rows each (0 = every row its own, the default; ``plants.envs`` option)."""
    loop_radius_max: float = 0.0
    """Stability shield (0 = off): every ``loop_check_every`` updates (after the critic warm-up of the
    off-policy agents), the actor's loop linearised on the training plant's FIR model
    (``linear_loop_radius``) must have a spectral radius <= this; otherwise the step is undone (see
    ``loop_shield``). Pure DDPG's collapse is a step across the stability boundary out of band, where
    the 50-60 Hz reward cannot see it (agents/policies/README.md)."""
    loop_check_every: int = 100
    """Updates between two shield checks (a pole count: ~0.01 s on ``fir``, ~0.04 s on ``fir-broadband``)."""
    loop_model: str = ""
    """The FIR model the shield linearises the loop on ("": the training plant). A ``perturbed:TIER``
    family is not one model: name its nominal, ``fir``, the model every controller here is designed on.
    Several joined by "+" (``fir+fir-broadband``): the loop must be inside the bound on each of them."""
    loop_shield: str = "rollback"
    """What the shield does to a step across: "rollback" (the last accepted weights; the actor's Adam
    state cleared and its lr halved, for agents with an actor optimizer of their own) or "project" (the
    largest fraction 1/2..1/16 of the step that stays inside, else none; lr kept) or "tangent" (the step
    less its component along the gradient of the excess of the loop's poles beyond radius - 0.002, the
    part that moved them outwards; then as "project" if still outside; obs = 0 only) or "tangent-each" (as
    "tangent", but against each such pole's own modulus gradient: the step keeps no component that moves
    any of them outwards, where "tangent" only removes the outward part of their summed excess)."""
    loop_linearise_at: str = "zero"
    """Where the shield linearises the actor: "zero" (obs = 0: the small-signal loop) or "visited" (the
    mean Jacobian over 256 observations of the latest rollout: the loop around the operating point the
    exciter holds, where a tanh actor's gain is lower; PPO only) or "zero+visited" (both loops must
    stay inside; PPO only)."""
    num_envs: int = 64
    """Plants stepped together (rows of the batched env)."""
    episode_steps: int = 2_000
    """Steps per episode (truncation); the paper used 1e5."""
    total_steps: int = 4_000_000
    """Plant-steps (transitions) to train for, summed over rows."""
    seed: int = 0
    """Seeds torch, the env and the exploration noise."""
    gamma: float = 0.95
    """Discount (the paper: 1, ``--set gamma=1``). 0.95 (a ~20-sample horizon) is every agent's default;
    on `fir`, whose secondary paths carry most of their energy at lags 40-49, it turns the action
    gradient uphill at 46-50 Hz and 0.99 does not (``discounted_path_alignment``; suite `pure-ddpg`)."""
    obs_scale: float = 10.0
    """Observation scale applied first in the actor and critic (V -> ~unit)."""
    actor_obs_scale: float = 0.0
    """The actor's own observation scale (0: ``obs_scale``). At 10 the sensors' ~0.1 V reach the first
    tanh layer at ~1, where it compresses: the trained recipe's actor has 2/3 of its small-signal gain at
    the observations the exciter holds, so the loop the critic sees and the small-signal loop the shield
    checks differ (``experiments/rl11/critic_direction.py``). At 1 the actor stays near-linear."""
    reward_scale: float | str = "auto"
    """Reward multiplier; "auto": 1 / (uncontrolled mean squared sensor sum under the training exciter)."""
    hidden: tuple = (200, 200, 200)
    """Hidden widths of actor and critic (the paper: three layers of 200 tanh units)."""
    threads: int = 2
    """torch.set_num_threads during training."""
    eval_every_steps: int = 50_000
    """Evaluate on sim1 every this many plant-steps (0: never)."""
    eval_seconds: float = 4.5
    """Scored seconds of each periodic sim1 evaluation (after a 1.5 s warm-up)."""
    select: str = "sim1-worst-psd"
    """Which checkpoint the actor file holds: "final", or "sim1-worst-psd" (best worst PSD-peak
    reduction over the periodic sim1 evaluations, seeds 1000+: model selection, reported as such)."""
    curve_every_steps: int = 50_000
    """Learning-curve row every this many plant-steps."""
    checkpoint_every_s: float = 60.0
    """Write the training checkpoint at least this often (seconds)."""
    eval_plant: str = "fir"
    """Plant of the periodic sim1 evaluation."""
    actor_bias: bool = False
    """Train the actor's biases. False (default): biases stay 0, the actor is an odd function of the
    observation (like the linear optimum), so it cannot emit a constant offset, which the FIR model
    would amplify 6-21x near DC."""
    max_wall_s: float = 0.0
    """Stop after this many seconds of training wall time (0: no limit; the budget is total_steps)."""
    select_plant: str = ""
    """Robust selection: "" (default) scores the periodic evaluation on ``eval_plant`` only; a plant
    name (e.g. "perturbed:medium") also evaluates ``select_members`` members of it (exciter and member
    seeds 1000+, never the robustness study's 0..31) and scores min(worst cell on ``eval_plant``, worst
    cell of the worst member)."""
    select_members: int = 8
    """Robust selection: members of ``select_plant`` per periodic evaluation."""
    select_loop_radius_max: float = 0.0
    """Robust selection on one linear model (e.g. ``select_plant=fir-broadband``): 0 (default) off; else
    a periodic evaluation is eligible only if the actor's obs = 0 loop on that model has spectral
    radius <= this (``linear_loop_radius``). A loop just past the unit circle at a lightly damped mode
    grows too slowly to show in a 4.5-s evaluation (policies README, session 20)."""
    actor_trainable: str = "all"
    """Which actor weights the RL optimizer moves: "all", or "last" (the output layer only: a small,
    linear change of the actor's gain, for fine-tuning a warm-started actor without detuning it)."""
    bc_teacher: str = ""
    """Variant switch. "" (default): pure RL from a near-zero actor. A controller name (e.g. "lqg",
    "fxlms-fb", built by ``agents.registry.make_controller`` on the ``bc_model`` model): the actor is first
    warm-started by behaviour cloning from that controller's actions on ``plant`` under ``scenario``
    (``behaviour_clone``), then fine-tuned by the RL agent. The provenance records the variant."""
    bc_teacher_options: dict = field(default_factory=dict)
    """Behaviour cloning: design options of the teacher (``DesignContext.options``), e.g.
    {"sensor_noise_v": 0.1, "effort_weight": 0.3}: a less aggressive, more robust LQG (see
    agents/policies/README.md for how the robust policies' teacher was chosen)."""
    bc_model: str = "fir"
    """Behaviour cloning: the teacher's design model (``DesignContext.model``: fir, ode, ode-corrected);
    an agent trained on ``ode`` clones a teacher designed on ``ode``."""
    bc_plant: str = ""
    """Behaviour cloning: plant the teacher runs on to make the data ("": ``plant``). Cloning a robust
    LQG on ``perturbed:TIER`` data gave loop-unstable clones; on ``fir`` data the clone works."""
    bc_rows: int = 32
    """Behaviour cloning: plant rows (exciter realisations) per data round."""
    bc_steps: int = 4000
    """Behaviour cloning: samples per row per data round (4 s at 1 kHz)."""
    bc_epochs: int = 10
    """Behaviour cloning: passes over the data after each round."""
    bc_dagger_rounds: int = 0
    """Behaviour cloning: extra DAgger rounds (the student drives half the rows, the teacher labels)."""
    bc_probe_v: float = 0.05
    """Behaviour cloning: RMS (V) of white probing noise on the applied drives (see ``teacher_rollout``)."""
    bc_method: str = "lsq-embed"
    """Behaviour cloning: "lsq-embed" (the least-squares linear map from observation to the teacher's
    drives, written into the tanh network's near-linear regime: identity-like hidden layers at a
    small scale; needs hidden widths >= 200), or "regression" (Adam on the MSE only). Either way
    ``bc_epochs`` of Adam regression follow."""
    bc_embed_scale: float = 0.05
    """lsq-embed: first-layer scale (pre-activation = scale x obs_scale x obs; keeps tanh near-linear)."""
    bc_ridge: float = 0.0
    """lsq-embed: ridge of the least-squares map, relative to the mean observation power (0: plain least
    squares, the shipped policies). Plants with tiny sensor signals (``ode``: ~5 mV RMS) give a
    collinear, large map that the float32 tanh network cannot carry; a small ridge fixes that."""
    bc_lr: float = 1e-3
    """Behaviour cloning: Adam learning rate."""
    effort_weight: float = 0.0
    """rho in the training reward -(||y||^2 + rho ||u||^2) (V^2 per V^2; 0 = the paper's reward). The
    classical designs (lqr, lqg) use 0.1. Applied to the drives actually applied (exploration included);
    the env's own reward and every evaluation stay the paper's."""


@dataclass
class OffPolicyConfig(CommonConfig):
    """Settings of the replay-based agents (ddpg, td3, sac)."""

    buffer_size: int = 1_000_000
    """FIFO replay capacity (transitions)."""
    batch_size: int = 64
    """Transitions per gradient step."""
    learning_starts: int = 10_000
    """Plant-steps collected before the first update."""
    updates_per_step: int = 1
    """Gradient steps per batched env step (num_envs transitions)."""
    tau: float = 0.005
    """Target-network soft-update rate (SoftUpdate)."""
    critic_bilinear: bool = False
    """Add a bilinear head a^T W obs to the critic's MLP (W starts at zero)."""
    critic_quadratic: bool = False
    """Add a quadratic head a^T W [obs, past drives, a] to the critic's MLP instead (W starts at zero;
    past drives with ``critic_past_actions``): the whole action-dependent part of a linear plant's
    quadratic Q, so dQ/da is linear in the loop state. Without it the dependence on the past drives
    must come from the tanh MLP's curvature; in the closed loop the drives are correlated with the
    sensors' history, and a critic that cannot carry them misreads their part."""
    critic_head_scale: float = 1.0
    """Factor on both inputs of the bilinear or quadratic head (the head's features grow by its
    square). Adam moves a weight by about the learning rate per step, so a head whose features are
    small (drives / 2 V, ~0.05) needs thousands of steps to reach the curvature of the true Q (measured:
    ``experiments/rl11/critic_direction.py``); a larger scale makes the needed weights small."""
    critic_concave: bool = False
    """With ``critic_quadratic``: the head's action-action block is -||L^T a||^2 (L 4 x 4, starting at
    0.1 I) instead of a free block, so the head's curvature in the drives is never of the wrong sign (a
    linear plant's Q is concave in the action; a free block was measured with two positive eigenvalues).
    With ``critic_bilinear``: the same term is added to the bilinear head a^T W obs."""
    critic_past_actions: bool = False
    """Asymmetric actor-critic: the critic(s) also see the last 50 applied drives (200 values, newest
    first), which with the sensor history make the FIR plant's state observable; the actor keeps the
    paper's observation, so the shipped policy is unchanged in form."""
    n_step: int = 1
    """n-step returns (TorchRL's MultiStepTransform on the replay buffer; 1 = TD(0), the paper's DDPG).
    An actuator's effect on the sensors lasts the 50 taps of the FIR paths (88 % of the secondary paths'
    energy is at lags >= 10), which one-step bootstrapping must carry back through the target network."""
    critic_warmup_updates: int = 1500
    """Critic-only gradient steps before the actor starts to move (a random critic's action gradient
    drives the feedback gain up and the loop unstable through the model's large out-of-band gain)."""
    loss_function: str = "smooth_l1"
    """Critic regression loss (smooth_l1 keeps the rare unstable transitions from dominating)."""
    lr_actor: float = 1e-5
    """Actor learning rate (Adam)."""
    lr_critic: float = 5e-4
    """Critic learning rate (Adam)."""
    explore_sigma_init_v: float = 0.1
    """RMS (V) of the band-limited exploration noise at the start."""
    explore_sigma_end_v: float = 0.05
    """RMS (V) of the exploration noise after the annealing."""
    explore_anneal_steps: int = 600_000
    """Plant-steps over which the noise RMS is annealed linearly."""
    explore_band_hz: tuple = (50.0, 60.0)
    """Pass band of the exploration noise (the model is trusted in 50-60 Hz only)."""
    explore_white_v: float = 0.002
    """RMS (V) of an extra white exploration component (lets the critic see out-of-band actions)."""
    observe: str = "sensors"
    """What the actor (and the critic) observe: "sensors", the paper's state, or "disturbance": the
    same 50 x 4 history of the disturbance estimate y - s^ * u, the training plant's FIR model
    applied to the drives (internal model control, ``agents.imc``; FIR training plants only). On
    its own model the loop is then open, so no stability shield applies."""
    cross_row_reward: bool = False
    """Common random numbers for the critic: store each row's reward less the mean reward, at the same
    step, of the other rows of its exciter group (needs ``exciter_groups`` with >= 2 rows per group).
    The rows of a group share the exciter, so the exciter's own vibration energy (nearly all of the
    reward while the drives are small) cancels; what is left depends on the row's drives, plus its
    mates' drives, which its action cannot change. The critic's action gradient is unchanged in
    expectation; its regression target loses the exciter's variance."""


def make_observer(cfg: CommonConfig, actor: ActorMLP | None = None):
    """The internal-model observer of ``cfg.observe == "disturbance"`` (None for "sensors"), with the
    training plant's FIR taps; marks ``actor`` so that its file records what it observes."""
    from agents.imc import OBSERVE, DisturbanceObserver

    kind = getattr(cfg, "observe", "sensors")
    if kind not in OBSERVE:
        raise BadInput(f"observe must be one of {', '.join(map(repr, OBSERVE))}, got {kind!r}")
    if kind == "sensors":
        return None
    if getattr(cfg, "loop_radius_max", 0.0):
        raise BadInput("observe='disturbance' opens the loop on the training model: loop_radius_max does not apply")
    if getattr(cfg, "bc_teacher", ""):
        raise BadInput("observe='disturbance': the bc_teacher clone is fitted on the sensors' history, not on this one")
    try:
        from plants.registry import make_plant

        weights = make_plant(cfg.plant).weights
        if weights.ndim != 3:
            raise AttributeError
    except AttributeError:
        raise BadInput(f"observe='disturbance' needs one FIR training plant (its taps are the internal "
                       f"model); {cfg.plant!r} is not one") from None
    if actor is not None:
        actor.observe, actor.observe_model = "disturbance", cfg.plant
    return DisturbanceObserver(weights, cfg.num_envs)


def leave_one_out(x: torch.Tensor, groups: int) -> torch.Tensor:
    """Common-random-numbers baseline: ``x`` (B, ...) -> x[i] minus the mean of x[j] over the other
    rows j of i's exciter group. Rows r with the same ``r // (B // groups)`` form a group
    (``plants.envs`` ``exciter_groups``); the baseline of row i does not depend on row i."""
    b = x.shape[0]
    n = b // groups
    a = x.reshape(groups, n, *x.shape[1:])
    others = (a.sum(1, keepdim=True) - a) / (n - 1)
    return (a - others).reshape(x.shape)


def require_groups(cfg: CommonConfig, option: str) -> None:
    """``option`` compares rows that share an exciter: refuse it without groups of >= 2 rows."""
    if not (cfg.exciter_groups and cfg.num_envs // cfg.exciter_groups >= 2):
        raise BadInput(f"{option} needs exciter_groups with >= 2 rows each (num_envs {cfg.num_envs}, "
                       f"exciter_groups {cfg.exciter_groups})")


_POS_INT = ("num_envs", "episode_steps", "total_steps", "threads", "loop_check_every", "batch_size",
            "buffer_size", "updates_per_step", "n_step", "rollout_steps", "epochs", "minibatch", "policy_delay",
            "actor_every", "window_steps", "horizon", "bc_rows", "bc_steps", "select_members")
_NONNEG_INT = ("seed", "random_tones", "exciter_groups", "learning_starts", "critic_warmup_updates",
               "explore_anneal_steps", "eval_every_steps", "curve_every_steps", "bc_epochs", "bc_dagger_rounds")
_POS = ("obs_scale", "eval_seconds", "critic_head_scale", "bc_embed_scale", "grad_clip", "init_std",
        "alpha_init", "clip_epsilon")
_NONNEG = ("train_sensor_noise_v", "explore_white_v", "explore_sigma_init_v", "explore_sigma_end_v",
           "policy_noise_v", "noise_clip_v", "effort_weight", "max_wall_s", "bc_probe_v", "bc_ridge",
           "critic_coeff", "checkpoint_every_s", "actor_obs_scale", "lr", "lr_actor", "lr_critic", "lr_alpha",
           "lr_end", "bc_lr", "loop_restore_radius")
_UNIT = {"gamma": (False, True), "tau": (False, True), "gae_lambda": (True, True),
         "lr_end_fraction": (True, True), "loop_radius_max": (True, True),
         "select_loop_radius_max": (True, True)}   # (0 allowed, 1 allowed)
# upper bounds on what allocates memory in proportion (rows, widths, stored transitions, samples): a
# mistyped size is refused with its bound before anything tries to allocate terabytes
_MAX = {"num_envs": 16_384, "batch_size": 1_048_576, "buffer_size": 10_000_000, "minibatch": 1_048_576,
        "rollout_steps": 100_000, "window_steps": 100_000, "horizon": 100_000, "n_step": 100_000,
        "bc_rows": 16_384, "bc_steps": 1_000_000, "select_members": 4_096, "threads": 1_024,
        "eval_seconds": 3_600.0}
MAX_HIDDEN_WIDTH = 8_192
_CHOICES = {"select": ("final", "sim1-worst-psd"), "loss_function": ("smooth_l1", "l2", "l1")}
_PLANTS = ("plant", "eval_plant", "loop_model", "select_plant", "bc_plant")


def check_config(cfg) -> None:
    """Refuse a setting of the wrong type or out of its range, before anything runs: ``BadInput`` naming
    the setting and what it accepts (``avcbench train`` exits 2 with it). Agents add their own checks."""
    from plants.registry import parse_plant_name

    defaults = {f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
                for f in dataclasses.fields(cfg)}
    for name, default in defaults.items():
        v = getattr(cfg, name)
        if name == "reward_scale":
            if v != "auto" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
                raise BadInput(f"reward_scale must be 'auto' or a number > 0, got {v!r}")
            continue
        if isinstance(default, bool):
            ok, what = isinstance(v, bool), "true or false"
        elif isinstance(default, int):
            ok, what = isinstance(v, int) and not isinstance(v, bool), "an integer"
        elif isinstance(default, float):
            ok, what = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), "a number"
        elif isinstance(default, str):
            ok, what = isinstance(v, str), "a string"
        elif isinstance(default, tuple):
            ok, what = isinstance(v, (list, tuple)) and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in v), "a list of numbers"
        elif isinstance(default, dict):
            ok, what = isinstance(v, dict), "a mapping"
        else:
            continue
        if not ok:
            raise BadInput(f"{name} must be {what}, got {v!r}")
        bad = ((name in _POS_INT and v < 1 and ">= 1") or (name in _NONNEG_INT and v < 0 and ">= 0")
               or (name in _POS and not v > 0 and "> 0") or (name in _NONNEG and v < 0 and ">= 0"))
        if name in _UNIT:
            zero, one = _UNIT[name]
            if not ((0 < v or (zero and v == 0)) and (v < 1 or (one and v == 1))):
                bad = f"in {'[' if zero else '('}0, 1{']' if one else ')'}"
        if name in _MAX and v > _MAX[name]:
            bad = f"at most {_MAX[name]:,}"
        if name in _CHOICES and v not in _CHOICES[name]:
            bad = f"one of {', '.join(map(repr, _CHOICES[name]))}"
        if bad:
            raise BadInput(f"{name} must be {bad}, got {v!r}")
        if name in _PLANTS and v:
            parts = v.split("+") if name == "loop_model" else [v]
            if not all(parts):
                raise BadInput(f"{name} must be model names joined by '+', got {v!r}")
            for part in parts:
                parse_plant_name(part)
    if not cfg.hidden or any(not isinstance(h, int) or isinstance(h, bool) or not 1 <= h <= MAX_HIDDEN_WIDTH
                             for h in cfg.hidden):
        raise BadInput(f"hidden must be a non-empty list of layer widths in 1..{MAX_HIDDEN_WIDTH:,}, "
                       f"got {list(cfg.hidden)!r}")
    if cfg.exciter_groups and cfg.num_envs % cfg.exciter_groups:
        raise BadInput(f"exciter_groups must be 0 or a divisor of num_envs {cfg.num_envs}, got {cfg.exciter_groups}")
    if getattr(cfg, "select_loop_radius_max", 0.0):
        if not cfg.select_plant:
            raise BadInput("select_loop_radius_max needs select_plant, the model to check the loop on")
        from plants.registry import design_model_weights

        design_model_weights(cfg.select_plant)   # one linear model: a family or the rig is refused here
    band = getattr(cfg, "explore_band_hz", None)
    if band is not None and not (len(band) == 2 and 0 <= band[0] < band[1] <= 500.0):
        raise BadInput(f"explore_band_hz must be [low, high] with 0 <= low < high <= 500 Hz, got {list(band)!r}")


def config_from_dict(cls, data: dict, where: str = "config"):
    """Build a config dataclass from a dict, refusing unknown keys (``BadInput``)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise BadInput(f"{where}: unknown setting(s) {', '.join(sorted(unknown))} for {cls.__name__}")
    data = dict(data)
    if "hidden" in data:
        data["hidden"] = tuple(data["hidden"])
    return cls(**data)


def next_multiple(steps: int, every: int) -> float:
    """The first multiple of ``every`` above ``steps`` (plant-steps); inf when ``every`` is 0.

    Periodic work (evaluation, curve rows) falls due at the first step count >= k * every, so a
    resumed run keeps the schedule of an uninterrupted one."""
    return (int(steps) // int(every) + 1) * int(every) if every else math.inf


def seed_everything(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    torch.set_num_threads(max(1, int(threads)))


# -- builders -----------------------------------------------------------------------------------
def make_train_env(cfg: CommonConfig):
    from plants.envs import make_env

    return make_env(cfg.plant, batch_size=cfg.num_envs, scenario=cfg.scenario, seed=cfg.seed,
                    max_steps=cfg.episode_steps, random_tones=cfg.random_tones,
                    sensor_noise_v=cfg.train_sensor_noise_v, exciter_groups=getattr(cfg, "exciter_groups", 0))


def auto_reward_scale(cfg: CommonConfig, n_steps: int = 3000) -> float:
    """1 / mean uncontrolled sum of squared sensors (V^2) under the training exciter (last 2/3 of n_steps)."""
    from plants.envs import make_env

    env = make_env(cfg.plant, batch_size=8, scenario=cfg.scenario, seed=cfg.seed + 7919, max_steps=n_steps,
                   random_tones=cfg.random_tones)
    td = env.reset()
    td["action"] = torch.zeros(8, N_ACT)
    rs = []
    for n in range(n_steps):
        out = env.step(td)
        if n >= n_steps // 3:
            rs.append(out["next", "reward"])
    return float(1.0 / (-torch.stack(rs).mean()).clamp_min(1e-12))


def resolve_reward_scale(cfg: CommonConfig) -> float:
    return auto_reward_scale(cfg) if cfg.reward_scale == "auto" else float(cfg.reward_scale)


def warm_start(cfg, resume: bool, log=None) -> tuple[dict | None, dict, float]:
    """The ``bc_teacher`` variant: (initial actor state_dict or None, provenance entries, wall seconds).
    Pure RL (``bc_teacher`` = "") and resumed runs return (None, {}, 0)."""
    if not getattr(cfg, "bc_teacher", "") or resume:
        return None, {}, 0.0
    make_observer(cfg)   # refuses a teacher for the internal-model observation before the cloning
    actor = make_actor(cfg)
    bc = behaviour_clone(actor, cfg, log)
    opts = getattr(cfg, "bc_teacher_options", {}) or {}
    teacher = cfg.bc_teacher + (f" {opts}" if opts else "")
    return actor.state_dict(), {"variant": f"behaviour-cloned from {teacher!r} ({cfg.bc_model} model, {cfg.scenario} "
                                           f"exciter, on {getattr(cfg, 'bc_plant', '') or cfg.plant}), then fine-tuned by RL on {cfg.plant}", "bc": bc}, bc["wall_s"]


def make_actor(cfg: CommonConfig, init_state: dict | None = None) -> ActorMLP:
    """The deterministic actor every agent ships (agents.mlp.ActorMLP). Its last layer starts 100x
    smaller than PyTorch's default and with zero bias: a random constant offset of ~1 V would meet
    the FIR model's 6-21 V/V gain near DC and swamp the first episodes."""
    actor = ActorMLP(hidden=tuple(cfg.hidden), obs_scale=float(getattr(cfg, "actor_obs_scale", 0.0)) or cfg.obs_scale)
    with torch.no_grad():
        actor.net[-1].weight.mul_(0.01)
        for name, p in actor.named_parameters():
            if name.endswith("bias") and not cfg.actor_bias:
                p.zero_()
        actor.net[-1].bias.zero_()
    if init_state is not None:
        actor.load_state_dict(init_state)
    return actor


def actor_trainables(params, cfg: CommonConfig) -> list:
    """The actor parameters an optimizer should move (biases excluded unless ``cfg.actor_bias``).
    ``params``: a loss module's TensorDictParams of the actor network. The rest are frozen
    (``select_trainable``)."""
    return select_trainable(params.flatten_keys().items(), cfg)


def select_trainable(named, cfg: CommonConfig) -> list:
    """Of the actor's ``named`` (name, parameter) pairs, those the RL optimizer moves: weights only
    unless ``cfg.actor_bias``; with ``actor_trainable`` "last", the output layer's only. The others
    are frozen (``requires_grad`` False). A parameter that takes gradients but that no optimizer
    owns is never zeroed: its gradient would build up over every update, and a gradient-norm clip
    over the network would spend its budget on that sum. Before session 23 it did: the actor's
    output bias reached a summed gradient of norm ~9 against ``grad_clip`` 10."""
    named = list(named)
    keep = [(k, v) for k, v in named if cfg.actor_bias or not k.endswith("bias")]
    mode = getattr(cfg, "actor_trainable", "all")
    if mode == "last":
        last = f"net.{2 * len(cfg.hidden)}."
        keep = [(k, v) for k, v in keep if last in k]
    elif mode != "all":
        raise BadInput(f"actor_trainable must be 'all' or 'last', got {mode!r}")
    if not keep:
        raise BadInput("actor_trainables: no actor parameter left to train")
    kept = {id(v) for _, v in keep}
    for _, v in named:
        if id(v) not in kept:
            v.requires_grad_(False)
    return [v for _, v in keep]


class CriticMLP(nn.Module):
    """Q(obs (..., 200) V, action (..., 4) V[, past drives (..., 200) V]) -> (..., 1): tanh MLP on
    [obs*obs_scale, action/2, past drives/2]; ``past_actions`` adds the third input (asymmetric critic)."""

    def __init__(self, hidden=(200, 200, 200), obs_scale: float = 10.0, action_scale_v: float = 2.0,
                 past_actions: bool = False, bilinear: bool = False, quadratic: bool = False,
                 head_scale: float = 1.0, concave: bool = False):
        super().__init__()
        # optional bilinear head a^T W obs (``quadratic``: a^T W [obs, past, a]): the part of Q through
        # which a linear plant's action gradient runs
        if bilinear and quadratic:
            raise BadInput("critic_bilinear and critic_quadratic are alternatives: set one")
        if concave and not (quadratic or bilinear):
            raise BadInput("critic_concave shapes the bilinear or quadratic head: it needs critic_bilinear or "
                           "critic_quadratic")
        # concave: the action-action block is -||L^T a||^2 (below), not part of the bilinear map
        width = OBS_DIM + ((HISTORY * N_ACT if past_actions else 0) + (0 if concave else N_ACT) if quadratic else 0)
        self.quadratic, self.head_scale = bool(quadratic), float(head_scale)
        self.curvature = nn.Parameter(0.1 * torch.eye(N_ACT)) if concave else None
        self.bilinear = nn.Bilinear(N_ACT, width, 1, bias=False) if (bilinear or quadratic) else None
        if self.bilinear is not None:
            nn.init.zeros_(self.bilinear.weight)
        layers: list[nn.Module] = []
        last = OBS_DIM + N_ACT + (HISTORY * N_ACT if past_actions else 0)
        for w in hidden:
            layers += [nn.Linear(last, w), nn.Tanh()]
            last = w
        layers.append(nn.Linear(last, 1))
        self.net = nn.Sequential(*layers)
        self.obs_scale, self.action_scale_v = float(obs_scale), float(action_scale_v)

    def forward(self, observation: torch.Tensor, action: torch.Tensor, *past: torch.Tensor) -> torch.Tensor:
        obs, act = observation * self.obs_scale, action / self.action_scale_v
        scaled_past = [p / self.action_scale_v for p in past]
        q = self.net(torch.cat([obs, act] + scaled_past, -1))
        hs = self.head_scale
        if self.curvature is not None:
            cross = torch.cat([obs] + scaled_past, -1) if self.quadratic else obs
            q = q + self.bilinear(act * hs, cross * hs) - ((act * hs) @ self.curvature).pow(2).sum(-1, keepdim=True)
        elif self.quadratic:
            q = q + self.bilinear(act * hs, torch.cat([obs] + scaled_past + [act], -1) * hs)
        elif self.bilinear is not None:
            q = q + self.bilinear(act * hs, obs * hs)
        return q


def critic_in_keys(cfg) -> list:
    """The critic's input keys (``past_actions`` with the asymmetric critic)."""
    return ["observation", "action"] + (["past_actions"] if getattr(cfg, "critic_past_actions", False) else [])


def make_critic(cfg) -> CriticMLP:
    return CriticMLP(cfg.hidden, cfg.obs_scale, past_actions=bool(getattr(cfg, "critic_past_actions", False)),
                     bilinear=bool(getattr(cfg, "critic_bilinear", False)),
                     quadratic=bool(getattr(cfg, "critic_quadratic", False)),
                     head_scale=float(getattr(cfg, "critic_head_scale", 1.0)),
                     concave=bool(getattr(cfg, "critic_concave", False)))


class ValueMLP(nn.Module):
    """V(obs (..., 200) V) -> (..., 1): tanh MLP on obs*obs_scale (PPO's critic)."""

    def __init__(self, hidden=(200, 200, 200), obs_scale: float = 10.0):
        super().__init__()
        layers: list[nn.Module] = []
        last = OBS_DIM
        for w in hidden:
            layers += [nn.Linear(last, w), nn.Tanh()]
            last = w
        layers.append(nn.Linear(last, 1))
        self.net = nn.Sequential(*layers)
        self.obs_scale = float(obs_scale)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation * self.obs_scale)


def make_replay_buffer(size: int, batch_size: int, n_step: int = 1, gamma: float = 0.95):
    """FIFO storage (oldest transitions overwritten), uniform sampling: the paper's FIFO replay.
    ``n_step`` > 1: TorchRL's ``MultiStepTransform`` turns the stored (rows, time) chunks into n-step
    transitions (discounted reward sum, the observation n steps on, ``steps_to_next_obs`` for the TD(0)
    estimator's gamma ** n); the buffer is then extended with (B, T) chunks."""
    import logging

    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout (breaks --json)
    if n_step <= 1:
        return TensorDictReplayBuffer(storage=LazyTensorStorage(int(size)), batch_size=int(batch_size))
    from torchrl.envs.transforms import MultiStepTransform

    return TensorDictReplayBuffer(storage=LazyTensorStorage(int(size), ndim=2), batch_size=int(batch_size),
                                  transform=MultiStepTransform(n_steps=int(n_step), gamma=float(gamma)))


class BandNoise:
    """Band-limited Gaussian exploration noise for B rows x 4 actuators, in volts.

    White noise through a 4th-order Butterworth band-pass (``band_hz``), scaled to RMS ``sigma_v``
    (annealed linearly from ``sigma_init_v`` to ``sigma_end_v`` over ``anneal_steps`` calls). Generated
    in chunks with per-row filter state; seeded. ``next()`` -> (B, 4) float32 tensor."""

    def __init__(self, batch: int, sigma_init_v: float, sigma_end_v: float, anneal_steps: int,
                 band_hz=(45.0, 65.0), fs_hz: float = 1000.0, seed: int = 0, chunk: int = 1000,
                 white_v: float = 0.0):
        from scipy.signal import butter, sosfilt

        self.b, self.chunk, self.white_v = batch, chunk, float(white_v)
        self.sigma_init, self.sigma_end, self.anneal = sigma_init_v, sigma_end_v, max(1, int(anneal_steps))
        self.sos = butter(4, list(band_hz), btype="bandpass", fs=fs_hz, output="sos")
        self.rng = np.random.default_rng([seed, 0xB0B])
        self.zi = np.zeros((self.sos.shape[0], batch, N_ACT, 2))
        # unit-RMS gain, measured on a long burn-in
        x, self.zi = sosfilt(self.sos, self.rng.standard_normal((batch, N_ACT, 4000)), axis=-1, zi=self.zi)
        self.unit = 1.0 / max(float(x[..., 2000:].std()), 1e-12)
        self.buf = np.zeros((chunk, batch, N_ACT), dtype=np.float32)
        self.pos = chunk
        self.calls = 0

    @property
    def sigma_v(self) -> float:
        frac = min(1.0, self.calls / self.anneal)
        return self.sigma_init + frac * (self.sigma_end - self.sigma_init)

    def next(self) -> torch.Tensor:
        from scipy.signal import sosfilt

        if self.pos >= self.chunk:
            x, self.zi = sosfilt(self.sos, self.rng.standard_normal((self.b, N_ACT, self.chunk)), axis=-1, zi=self.zi)
            self.buf = np.ascontiguousarray(np.moveaxis(x * self.unit, -1, 0), dtype=np.float32)
            self.white = (self.white_v * self.rng.standard_normal(self.buf.shape)).astype(np.float32)
            self.pos = 0
        out = torch.from_numpy(self.buf[self.pos]) * self.sigma_v + torch.from_numpy(self.white[self.pos])
        self.pos += 1
        self.calls += 1
        return out

    def state_dict(self) -> dict:
        return {"calls": self.calls}

    def load_state_dict(self, sd: dict) -> None:
        self.calls = int(sd["calls"])


# -- quick evaluation (plants only: agents never import bench) ------------------------------------
def quick_eval(actor: ActorMLP, plant: str = "fir", scenario: str = "sim1", seconds: float = 4.5,
               warmup_s: float = 1.5, seed: int = 1000, batch: int = 2) -> dict:
    """Closed-loop score of a frozen actor, batched over ``batch`` exciter seeds, in the loop of
    ``bench.evaluate`` (u(n) = actor(y(n-1) history), clipped to +-2 V). PSD: Welch, Hann, 4096-sample
    segments, 50 % overlap; peak = max within +-0.5 Hz of each tone (or of the 50-60 Hz band).

    Returns {"rms_red_pct": (4,) median over seeds, "psd_red_pct": (4, T) median, "worst_psd_pct",
    "worst_rms_pct" (worst cells of the medians), "worst_member_psd_pct", "worst_member_rms_pct" (worst
    cell of any row), "stable"}. ``perturbed:TIER`` plants: row r is member seed + r."""
    from scipy.signal import welch

    from plants.registry import make_plant
    from plants.scenarios import make_scenario

    scen = make_scenario(scenario)
    p = make_plant(plant, batch_size=batch, seed=seed)
    fs = p.fs_hz
    n_w, n = int(warmup_s * fs), int((warmup_s + seconds) * fs)
    x0 = scen.drive(n, fs, seed=seed, batch=batch)
    drive = np.zeros((batch, n, 5))
    drive[:, :, 0] = x0
    p.reset()
    if p.linear:
        yu = p.simulate(drive)
    else:
        yu = np.stack([p.step(drive[:, k]) for k in range(n)], 1)
    p.reset()
    p.manual_seed(seed)
    hist = np.zeros((batch, OBS_DIM), np.float32)
    yc = np.zeros((batch, n, 4))
    y = np.zeros((batch, 4))
    u = np.zeros((batch, 4))
    observer = None
    if getattr(actor, "observe", "sensors") == "disturbance":
        from agents.imc import DisturbanceObserver
        from plants.registry import design_model_weights

        observer = DisturbanceObserver(design_model_weights(actor.observe_model), batch)
    stable = True
    forward = FrozenForward(actor)       # actor(hist), bit for bit, at a third of the cost per step
    for k in range(n):
        if observer is not None:
            hist = observer.push(y, u)
        else:
            hist = np.concatenate([y.astype(np.float32), hist[:, :-4]], 1)
        u = forward(hist).clip(-2, 2)
        drive[:, k, 1:] = u
        y = p.step(drive[:, k])
        if not np.all(np.isfinite(y)) or np.abs(y).max() > 50:
            stable = False
            y = np.nan_to_num(np.clip(y, -50, 50))
        yc[:, k] = y
    yu, yc = yu[:, n_w:], yc[:, n_w:]
    rms_u, rms_c = np.sqrt((yu**2).mean(1)), np.sqrt((yc**2).mean(1))
    rms_red = 100 * (1 - rms_c / rms_u)
    f, pu = welch(yu, fs=fs, window="hann", nperseg=min(4096, yu.shape[1]), axis=1)
    _, pc = welch(yc, fs=fs, window="hann", nperseg=min(4096, yu.shape[1]), axis=1)
    bands = [(t - 0.5, t + 0.5) for t in scen.tones_hz] if scen.tonal else [scen.peak_band_hz]
    red = []
    for lo, hi in bands:
        m = (f >= lo) & (f <= hi)
        if not m.any():  # short records: the nearest bin
            m = np.abs(f - (lo + hi) / 2) == np.abs(f - (lo + hi) / 2).min()
        red.append(100 * (1 - pc[:, m].max(1) / pu[:, m].max(1)))  # (batch, 4)
    psd_red = np.stack(red, -1)  # (batch, 4, T)
    med_rms, med_psd = np.median(rms_red, 0), np.median(psd_red, 0)
    return {"rms_red_pct": med_rms.tolist(), "psd_red_pct": med_psd.tolist(),
            "worst_psd_pct": float(med_psd.min()), "worst_rms_pct": float(med_rms.min()),
            "worst_member_psd_pct": float(psd_red.min()), "worst_member_rms_pct": float(rms_red.min()),
            "stable": stable}



# -- critic diagnostics: the exact action gradient of an FIR plant --------------------------------
def exact_action_gradient(weights: np.ndarray, sensors_v: np.ndarray, gamma: float) -> np.ndarray:
    """The open-loop action gradient of the discounted return on an FIR plant (the oracle a critic's
    dQ/da is checked against). With the actor at zero, a drive change da at step n moves sensor o at
    step n + k by ``weights[o, 1 + a, k] da_a``, so for the reward -||y||^2 (V^2)

        dQ/da_n = -2 sum_k gamma^k G_k^T y(n + k),   k = 0 .. N-1  (exact; the FIR's effect ends at N).

    ``weights`` (4, 5, N) V/V (input 0 = exciter), ``sensors_v`` (T, B, 4) the sensors y(n) after the
    drive of step n. Returns (T - N + 1, B, 4) V^2/V, for steps 0 .. T - N."""
    g = np.asarray(weights, dtype=np.float64)[:, 1:, :]
    n_taps = g.shape[-1]
    t = sensors_v.shape[0] - n_taps + 1
    if t <= 0:
        raise BadInput(f"exact_action_gradient: {sensors_v.shape[0]} samples, need more than {n_taps}")
    out = np.zeros((t, sensors_v.shape[1], N_ACT))
    for k in range(n_taps):
        out += (gamma ** k) * np.einsum("oa,nbo->nba", g[:, :, k], sensors_v[k:k + t])
    return -2.0 * out


def discounted_path_alignment(weights: np.ndarray, gamma: float, freqs_hz, fs_hz: float = 1000.0) -> np.ndarray:
    """How well the discounted return's action gradient keeps the phase of the true one, per frequency.

    A critic with discount gamma learns the secondary paths as S_gamma(f) = sum_k gamma^k G_k e^{-j2pi f k/fs}
    (``exact_action_gradient``), where the mean-square vibration sees S(f) (gamma = 1). A gradient step
    lowers the vibration at f only if every eigenvalue of S_gamma(f)^H S(f) has a positive real part
    (the FxLMS convergence condition). ``weights`` (4, 5, N) V/V (input 0 = exciter), ``freqs_hz`` (F,).
    Returns (F,) the worst eigenvalue's cos(angle): 1 = no bias, < 0 = the step raises the vibration
    at that frequency."""
    g = np.asarray(weights, dtype=np.float64)[:, 1:, :]
    k = np.arange(g.shape[-1])
    out = []
    for f in np.atleast_1d(np.asarray(freqs_hz, dtype=np.float64)):
        z = np.exp(-2j * np.pi * f / fs_hz * k)
        ev = np.linalg.eigvals(((g * gamma ** k) * z).sum(-1).conj().T @ (g * z).sum(-1))
        out.append(float(np.min(ev.real / np.maximum(np.abs(ev), 1e-300))))
    return np.array(out)


LONG_MODEL_TAPS = 100
"""Above this many taps the loop's radius comes from pole counts (``loop_radius_by_count``), not from
the loop matrix's eigenvalues (0.07-0.09 s for ``fir``'s 50 taps, 7.5-8.8 s for ``fir-broadband``'s 600)."""


def linear_loop_radius(actor: ActorMLP, plant: str = "fir", fs_hz: float = 1000.0, weights=None,
                       obs=None) -> dict:
    """Stability of the closed loop of the actor linearised at obs = 0 with an FIR plant's secondary
    paths: u(n) = J obs(n), obs(n) = [y(n-1), ..., y(n-50)], y(n) = sum_k G_k u(n-k) + disturbance.
    J (4, 200) is the actor's Jacobian (V/V). The loop state [y(n-1..n-50), u(n-1..n-L+1)] evolves by
    one matrix; its spectral radius < 1 is stability of the unclipped loop. Returns {"radius",
    "frequency_hz" of the dominant pole, "gain_norm" (Frobenius norm of J)}. ``weights``: the
    plant's taps (4, 5, L), if already at hand (else those of ``plant``). ``obs`` (N, 200) V: use the
    mean of the Jacobians at these observations instead of the one at 0 (the loop around an operating
    point). Above ``LONG_MODEL_TAPS`` taps, by pole counts (``loop_radius_by_count``: the radius to
    1e-6, the frequency to ~0.01 Hz)."""
    if weights is None:
        from plants.registry import design_model_weights

        weights = design_model_weights(plant)
    jac = actor_jacobian(actor, obs)
    return {**loop_dominant_pole(jac, weights, fs_hz), "gain_norm": float(np.linalg.norm(jac))}


def loop_dominant_pole(jac: np.ndarray, weights: np.ndarray, fs_hz: float = 1000.0) -> dict:
    """{"radius", "frequency_hz"} of the largest pole of ``linear_loop_matrix(jac, weights)``: its
    eigenvalues up to ``LONG_MODEL_TAPS`` taps, bisection on pole counts above (``loop_radius_by_count``)."""
    weights = np.asarray(weights)
    if weights.shape[-1] > LONG_MODEL_TAPS:
        return loop_radius_by_count(jac, weights, fs_hz=fs_hz)
    return _eigen_dominant_pole(jac, weights, fs_hz)


def _eigen_dominant_pole(jac: np.ndarray, weights: np.ndarray, fs_hz: float) -> dict:
    ev = np.linalg.eigvals(linear_loop_matrix(jac, weights))
    i = int(np.argmax(np.abs(ev)))
    return {"radius": float(np.abs(ev[i])), "frequency_hz": float(abs(np.angle(ev[i])) * fs_hz / (2 * np.pi))}


def actor_jacobian(actor: ActorMLP, obs=None) -> np.ndarray:
    """The actor's Jacobian d action / d obs (4, 200) V/V at obs = 0, or the mean of its Jacobians at
    the observations ``obs`` (N, 200) V."""
    was = actor.training
    actor.eval()
    if obs is None:
        jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM))
    else:
        x = torch.as_tensor(obs, dtype=torch.float32).reshape(-1, OBS_DIM)
        # d/dx_i of the batch mean is J(x_i) / N: summed over i, the mean Jacobian
        jac = torch.autograd.functional.jacobian(lambda o: actor(o).mean(0), x).sum(1)
    actor.train(was)
    return jac.detach().numpy().astype(np.float64)


def loop_radius_by_count(jac: np.ndarray, weights: np.ndarray, tol: float = 1e-6, fs_hz: float = 1000.0) -> dict:
    """The loop's dominant pole (``linear_loop_matrix``'s) by bisection on ``LoopPoleCount`` over
    [0.9, 1.5], for long FIR models, where the eigenvalues cost seconds: {"radius" (to ``tol``),
    "frequency_hz" (``LoopPoleCount.steepest_frequency_hz``)}. Outside that range (the
    contour's R^k scaling would overflow below it), or where a count is not resolved, it falls back to
    the eigenvalues."""
    lo, hi = 0.9, 1.5
    if LoopPoleCount(weights, lo).count(jac) and LoopPoleCount(weights, hi).count(jac) == 0:
        while hi - lo > tol:
            mid = 0.5 * (lo + hi)
            n = LoopPoleCount(weights, mid).count(jac)
            if n is None:
                break
            lo, hi = (mid, hi) if n > 0 else (lo, mid)
        else:
            return {"radius": 0.5 * (lo + hi),
                    "frequency_hz": LoopPoleCount(weights, lo).steepest_frequency_hz(jac, fs_hz)}
    return _eigen_dominant_pole(jac, weights, fs_hz)


def linear_loop_matrix(jac: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The one-step matrix of the loop u(n) = J obs(n), obs(n) = [y(n-1), ..., y(n-50)], with the FIR
    secondary paths of ``weights`` (4, 5, L) V/V; ``jac`` (4, 200) V/V. State [y(n-1..n-50),
    u(n-1..n-L+1)]; its eigenvalues are the loop's poles."""
    g = np.asarray(weights)[:, 1:, :]                                # (4 sensors, 4 actuators, L)
    n_lag = g.shape[2]
    ny, nu = OBS_DIM, N_ACT * (n_lag - 1)
    m = np.zeros((ny + nu, ny + nu))
    # y(n) = G_0 J Y + sum_{k>=1} G_k u(n-k); Y' = [y(n), Y[:-4]]; U' = [J Y, U[:-4]]
    m[:4, :ny] = g[:, :, 0] @ jac
    for k in range(1, n_lag):
        m[:4, ny + 4 * (k - 1): ny + 4 * k] = g[:, :, k]
    m[4:ny, :ny - 4] = np.eye(ny - 4)
    if nu:
        m[ny:ny + 4, :ny] = jac
        m[ny + 4:, ny:ny + nu - 4] = np.eye(nu - 4)
    return m


class LoopPoleCount:
    """How many poles the loop of ``linear_loop_matrix`` has outside a radius, by the argument principle
    instead of the loop matrix's eigenvalues (which cost ~O((200 + 4 L)^3): 7.5-8.8 s for the 600-tap
    ``fir-broadband`` here).

    The loop u = K y, y = G u + d (G(w) = sum_k G_k w^k the secondary paths, K(w) = sum_i J_i w^i the
    actor's Jacobian on y(n-i), i = 1..50, w = z^-1) has characteristic polynomial p(w) =
    det(I - G(w) K(w)) in w, with p(0) = 1 and no poles: a loop pole z with |z| > ``radius`` is a zero
    of p inside |w| < 1 / ``radius``, and their number is p's winding number around that circle
    (the generalised Nyquist criterion on a shrunk unit circle). p is sampled by FFT on a uniform grid
    of ``n_grid`` angles (default: 8x its degree, at least 4,096); a step whose phase change exceeds
    pi/4 (a zero near the circle) is subdivided, by direct evaluation, until none does. ``weights``
    (4, 5, L) V/V, input 0 = exciter."""

    MAX_STEP_RAD = np.pi / 4
    SPLIT = 16
    MAX_DEPTH = 8

    def __init__(self, weights: np.ndarray, radius: float, n_grid: int | None = None):
        if not 0 < radius <= 1.5:
            raise BadInput(f"LoopPoleCount: radius must be in (0, 1.5], got {radius}")
        g = np.asarray(weights, dtype=np.float64)[:, 1:, :]                     # (4 sens, 4 act, L)
        self.big_r = 1.0 / float(radius)                                      # |w| on the contour
        self.g_taps = g * self.big_r ** np.arange(g.shape[-1])
        self.k_pow = self.big_r ** np.arange(1, HISTORY + 1)                  # K_i at w^i, i = 1..50
        degree = N_ACT * (g.shape[-1] - 1 + HISTORY)
        self.n_grid = int(n_grid or max(4096, 1 << int(np.ceil(np.log2(8 * degree)))))
        if self.n_grid < max(g.shape[-1], HISTORY + 1):
            raise BadInput(f"LoopPoleCount: n_grid {self.n_grid} below the {g.shape[-1]} taps")
        # G on the grid: sum_k c_k e^{+j phi_m k} = N * ifft(c)
        self.g_grid = np.moveaxis(np.fft.ifft(self.g_taps, n=self.n_grid, axis=-1) * self.n_grid, -1, 0)

    def _k_taps(self, jac: np.ndarray) -> np.ndarray:
        """(4 act, 4 sens, 50): K_i = J[:, 4(i-1):4i] scaled by R^i."""
        jac = np.asarray(jac, dtype=np.float64)
        return jac.reshape(N_ACT, HISTORY, -1).transpose(0, 2, 1) * self.k_pow

    def _p_grid(self, k_taps: np.ndarray) -> np.ndarray:
        """p on the uniform grid phi_m = 2 pi m / n_grid, (n_grid,) complex."""
        k_grid = np.moveaxis(np.fft.ifft(k_taps, n=self.n_grid, axis=-1) * self.n_grid, -1, 0)
        # ifft puts tap index 0 at w^0; K's taps start at w^1: multiply by w = e^{j phi} (R is in the taps)
        k_grid = k_grid * np.exp(2j * np.pi * np.arange(self.n_grid) / self.n_grid)[:, None, None]
        return np.linalg.det(np.eye(4) - self.g_grid @ k_grid)

    def steepest_frequency_hz(self, jac: np.ndarray, fs_hz: float = 1000.0) -> float:
        """Where p's phase turns fastest, as a frequency in [0, fs/2] Hz: with the radius just inside a
        pole, that pole's frequency. The grid's steepest step, then 256 points over the three steps
        around it (to fs / n_grid / 85)."""
        k_taps = self._k_taps(jac)
        p = self._p_grid(k_taps)
        i = int(np.argmax(np.abs(np.angle(np.roll(p, -1) / p))))
        step = 2 * np.pi / self.n_grid
        phi = np.linspace((i - 1) * step, (i + 2) * step, 257)
        q = self._p_at(phi, k_taps)
        j = int(np.argmax(np.abs(np.angle(q[1:] / q[:-1]))))
        at = (0.5 * (phi[j] + phi[j + 1])) % (2 * np.pi)
        return float(min(at, 2 * np.pi - at) * fs_hz / (2 * np.pi))

    def _p_at(self, phi: np.ndarray, k_taps: np.ndarray) -> np.ndarray:
        """p(R e^{j phi}) by direct evaluation, (len(phi),) complex."""
        eg = np.exp(1j * np.outer(phi, np.arange(self.g_taps.shape[-1])))
        ek = np.exp(1j * np.outer(phi, np.arange(1, HISTORY + 1)))
        gm = np.einsum("oak,pk->poa", self.g_taps, eg)
        km = np.einsum("ask,pk->pas", k_taps, ek)
        return np.linalg.det(np.eye(4) - gm @ km)

    def _phase_change(self, phi_a, p_a, phi_b, p_b, k_taps, depth) -> float:
        """Phase change of p from phi_a to phi_b, subdividing while a step exceeds MAX_STEP_RAD."""
        if depth > self.MAX_DEPTH:
            return math.nan
        phi = np.linspace(phi_a, phi_b, self.SPLIT + 1)
        p = np.concatenate([[p_a], self._p_at(phi[1:-1], k_taps), [p_b]])
        if not np.all(np.isfinite(p)) or np.any(p == 0):
            return math.nan
        d = np.angle(p[1:] / p[:-1])
        total = 0.0
        for i in range(self.SPLIT):
            if abs(d[i]) > self.MAX_STEP_RAD:
                total += self._phase_change(phi[i], p[i], phi[i + 1], p[i + 1], k_taps, depth + 1)
            else:
                total += d[i]
        return total

    def count(self, jac: np.ndarray) -> int | None:
        """The number of loop poles with |z| > radius for the actor Jacobian ``jac`` (4, 200) V/V;
        None if the winding number is not resolved (a zero on the circle to ~1e-10 rad): then use
        ``linear_loop_matrix``'s eigenvalues."""
        k_taps = self._k_taps(jac)
        p = self._p_grid(k_taps)
        if not np.all(np.isfinite(p)) or np.any(p == 0):
            return None
        p = np.append(p, p[0])
        d = np.angle(p[1:] / p[:-1])
        phi = 2 * np.pi * np.arange(self.n_grid + 1) / self.n_grid
        wide = np.flatnonzero(np.abs(d) > self.MAX_STEP_RAD)
        for i in wide:
            d[i] = self._phase_change(phi[i], p[i], phi[i + 1], p[i + 1], k_taps, 1)
        turns = float(np.sum(d)) / (2 * np.pi)
        if not math.isfinite(turns) or abs(turns - round(turns)) > 0.05:
            return None
        return int(round(turns))


class LoopRestore:
    """Moves an actor's small-signal loop (linearised at obs = 0, on the training plant's FIR model;
    ``linear_loop_matrix``) back inside a pole radius by gradient steps on
    P = sum over the loop's poles p of max(0, |p| - radius)^2.

    The policy gradient of a discounted return hardly sees a loop pole that drifts towards the unit
    circle out of the trained band (its ringing outlasts the ~1 / (1 - gamma) horizon and the 50-60 Hz
    exciter does not excite it). A shield (``StabilityShield``) can only shorten the step that crossed;
    this tells the actor which way is stable. The steps are plain gradient steps outside the
    optimiser (an Adam step moves every weight by about its learning rate, far past a linearisation):
    the Gauss-Newton length 2 P / |grad P|^2, halved until P falls, at most ``max_steps`` of them."""

    def __init__(self, plant: str, radius: float, weights=None, max_steps: int = 8):
        from plants.registry import design_model_weights

        if not 0 < radius < 1:
            raise BadInput(f"loop_restore_radius must be in (0, 1), got {radius}")
        try:
            w = design_model_weights(plant) if weights is None else weights
        except Exception as exc:
            raise BadInput(f"loop_restore_radius needs an FIR training plant; {plant!r}: {exc}") from None
        self.m0 = torch.from_numpy(linear_loop_matrix(np.zeros((N_ACT, OBS_DIM)), w))
        self.g0 = torch.from_numpy(np.asarray(w)[:, 1:, 0].astype(np.float64))     # (4 sensors, 4 actuators)
        self.radius, self.max_steps = float(radius), int(max_steps)
        self.restores = 0

    def _loop_matrix(self, actor: ActorMLP, create_graph: bool) -> torch.Tensor:
        """``linear_loop_matrix`` of the actor's Jacobian at obs = 0, differentiable in its weights."""
        jac = torch.autograd.functional.jacobian(actor, torch.zeros(OBS_DIM), create_graph=create_graph).double()
        m = self.m0.clone()
        m[:N_ACT, :OBS_DIM] = self.g0 @ jac
        m[OBS_DIM:OBS_DIM + N_ACT, :OBS_DIM] = jac
        return m

    def penalty(self, actor: ActorMLP, grad: bool = False):
        """(P, largest pole radius, {parameter: dP/dparameter} if ``grad``)."""
        params = [p for p in actor.parameters() if p.requires_grad]
        with torch.enable_grad() if grad else torch.no_grad():
            mod = torch.linalg.eigvals(self._loop_matrix(actor, grad)).abs()
            pen = torch.relu(mod - self.radius).pow(2).sum()
            g = {}
            if grad and float(pen.detach()) > 0:
                gs = torch.autograd.grad(pen, params, allow_unused=True)
                g = {p: gi.to(p.dtype) for p, gi in zip(params, gs) if gi is not None}
        return float(pen.detach()), float(mod.detach().max()), g

    def pole_gradients(self, actor: ActorMLP) -> list:
        """[{parameter: d|p|/dparameter}] for each loop pole p above the radius (a complex pair once)."""
        params = [p for p in actor.parameters() if p.requires_grad]
        with torch.enable_grad():
            ev = torch.linalg.eigvals(self._loop_matrix(actor, True))
            mods, imag = ev.detach().abs(), ev.detach().imag
            picks = [i for i in range(len(ev)) if float(mods[i]) > self.radius and float(imag[i]) >= 0]
            out = []
            for n, i in enumerate(picks):
                gs = torch.autograd.grad(ev[i].abs(), params, allow_unused=True, retain_graph=n < len(picks) - 1)
                out.append({p: gi.to(p.dtype) for p, gi in zip(params, gs) if gi is not None})
        return out

    def restore(self, actor: ActorMLP) -> tuple[float, float]:
        """Step ``actor`` in place until no pole is beyond ``radius`` (or ``max_steps``); returns the
        largest pole radius (before, after)."""
        pen, top0, g = self.penalty(actor, grad=True)
        top = top0
        for _ in range(self.max_steps):
            if pen <= 0:
                break
            norm2 = sum(float(gi.pow(2).sum()) for gi in g.values())
            if not np.isfinite(norm2) or norm2 <= 0:
                break
            start = {p: p.detach().clone() for p in g}
            step = 2 * pen / norm2      # Gauss-Newton: to zero excess on the linearised poles
            for _ in range(10):      # halve until the penalty falls
                with torch.no_grad():
                    for p, gi in g.items():
                        p.copy_(start[p] - step * gi)
                new_pen, new_top, _ = self.penalty(actor)
                if new_pen < pen:
                    break
                step *= 0.5
            else:
                with torch.no_grad():
                    for p in g:
                        p.copy_(start[p])
                break
            pen, top, g = self.penalty(actor, grad=True)
        if top0 > self.radius:
            self.restores += 1
        return top0, top


LINEARISE_AT = ("zero", "visited", "zero+visited")
SHIELDS = ("rollback", "project", "tangent", "tangent-each")
"""What the stability shield does to a step that crosses the bound (``loop_shield``)."""
"""Where the stability shield linearises the actor: at obs = 0 (the small-signal loop), at the mean
Jacobian over the latest rollout's observations (PPO), or both, keeping the worse radius."""


class StabilityShield:
    """The ``loop_radius_max`` option of the agents: keeps the actor's linearised loop on the training
    plant's FIR model (or ``loop_model``'s) inside the radius, by going back to the last accepted
    weights. A check counts the loop's poles outside the bound (``LoopPoleCount``: 0.006 s for ``fir``,
    0.035 s for the 600-tap ``fir-broadband``, against 0.07 s and 7.5 s for the loop matrix's
    eigenvalues, measured on the shipped ``reinforce-bb``, ``bench.perf.loop_check_timing``); the radius
    itself, for the log, is computed only when a check fails."""

    def __init__(self, actor: ActorMLP, opt_actor, cfg, log=None):
        from plants.registry import design_model_weights

        if getattr(cfg, "loop_shield", "rollback") not in SHIELDS:
            raise BadInput(f"loop_shield must be one of {', '.join(map(repr, SHIELDS))}, got {cfg.loop_shield!r}")
        if cfg.loop_shield.startswith("tangent") and getattr(cfg, "loop_linearise_at", "zero") != "zero":
            raise BadInput(f"loop_shield={cfg.loop_shield!r} linearises at obs = 0 (loop_linearise_at='zero')")
        self.models = (getattr(cfg, "loop_model", "") or cfg.plant).split("+")
        self.model_weights = []
        for model in self.models:
            try:
                self.model_weights.append(design_model_weights(model))
            except Exception as exc:
                raise BadInput(f"loop_radius_max needs an FIR model to check the loop on; {model!r}: {exc} "
                               "(set loop_model, e.g. loop_model=fir, or loop_radius_max=0)") from None
        if len(self.models) > 1 and cfg.loop_shield.startswith("tangent"):
            raise BadInput(f"loop_shield={cfg.loop_shield!r} projects on one model's poles; loop_model names "
                           f"{len(self.models)} ({cfg.loop_model!r})")
        self.weights = self.model_weights[0]
        if getattr(cfg, "loop_linearise_at", "zero") not in LINEARISE_AT:
            raise BadInput(f"loop_linearise_at must be one of {', '.join(map(repr, LINEARISE_AT))}, "
                           f"got {cfg.loop_linearise_at!r}")
        self.actor, self.opt, self.cfg = actor, opt_actor, cfg
        self.obs = None   # "visited": the caller sets the observations (N, 200) to linearise at
        self.log = log or (lambda m: print(m, file=sys.stderr))
        self.safe = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        self.rollbacks = 0
        # what became of each step across the bound: the tangent projection alone brought it inside,
        # a fraction of it was kept, none of it, or the actor went back (with its lr halved)
        self.outcomes = {"tangent": 0, "part": 0, "none": 0, "rollback": 0}
        self.counters = [LoopPoleCount(w, cfg.loop_radius_max) for w in self.model_weights]
        self.last_radius = None   # the radius at the last failed check (an accepted one only counts poles)
        self.tangent = None     # "tangent": the LoopRestore whose penalty gradient gives the outward direction

    def _jacobians(self) -> list:
        where = getattr(self.cfg, "loop_linearise_at", "zero")
        at = {"zero": [None], "visited": [self.obs], "zero+visited": [None, self.obs]}[where]
        return [actor_jacobian(self.actor, x) for x in at]

    def _radius(self) -> float:
        """The loop's radius, the worst over the models (and, "zero+visited", the two loops). By the
        eigenvalues for a short model, by bisection on pole counts (``loop_radius_by_count``) for a long one."""
        return max(loop_dominant_pole(j, w)["radius"] for j in self._jacobians() for w in self.model_weights)

    def inside(self) -> bool:
        """Whether the actor's loop is inside the bound now, on every model: no loop pole beyond it, by
        ``LoopPoleCount`` (the eigenvalues where that is unresolved). Undoes nothing."""
        for jac in self._jacobians():
            for w, counter in zip(self.model_weights, self.counters):
                n = counter.count(jac)
                if n is None:
                    n = int(np.sum(np.abs(np.linalg.eigvals(linear_loop_matrix(jac, w))) > self.cfg.loop_radius_max))
                if n:
                    return False
        return True

    def check(self, updates: int) -> None:
        """Enforce the bound if ``updates`` is a check point (every ``loop_check_every``, after the warm-up)."""
        cfg = self.cfg
        if updates <= getattr(cfg, "critic_warmup_updates", 0) or updates % max(1, int(cfg.loop_check_every)):
            return
        self.enforce(updates)

    def enforce(self, updates: int) -> None:
        """Check the loop now; accept the weights, or undo the step since the last accepted ones."""
        cfg = self.cfg
        if self.inside():
            self.last_radius = None
            self.safe = {k: v.detach().clone() for k, v in self.actor.state_dict().items()}
            return
        self.last_radius = r = self._radius()
        self.rollbacks += 1
        if cfg.loop_shield.startswith("tangent"):
            # drop the step's component along the gradient of the near-boundary poles' excess (the part
            # that moved them outwards) and keep the rest; then halve as "project" does if still outside
            if self.tangent is None:
                self.tangent = LoopRestore(cfg.plant, min(max(1e-6, cfg.loop_radius_max - 0.002), 1 - 1e-6), weights=self.weights)
            params = dict(self.actor.named_parameters())
            step = {k: v.detach().clone() - self.safe[k] for k, v in self.actor.state_dict().items()}
            if cfg.loop_shield == "tangent":
                grads = [self.tangent.penalty(self.actor, grad=True)[2]]
            else:
                grads = self.tangent.pole_gradients(self.actor)
            # only what the optimiser moved (untrained biases, a frozen layer stay where they are)
            gs = [{k: grad[params[k]] for k in step if k in params and params[k] in grad and bool(step[k].any())}
                  for grad in grads]
            for _ in range(4 if len(gs) > 1 else 1):       # alternating projections onto {g_i . step <= 0}
                for g in gs:
                    dot = sum(float((step[k] * g[k]).sum()) for k in g)
                    norm2 = sum(float(g[k].pow(2).sum()) for k in g)
                    if dot > 0 and norm2 > 0:
                        for k in g:
                            step[k] = step[k] - (dot / norm2) * g[k]
            with torch.no_grad():
                self.actor.load_state_dict({k: self.safe[k] + step[k] for k in step})
            if self.inside():
                self.safe = {k: v.detach().clone() for k, v in self.actor.state_dict().items()}
                self.outcomes["tangent"] += 1
                return
        if cfg.loop_shield in ("project", "tangent", "tangent-each"):
            # the largest fraction 2^-j (j = 1..4) of the step since the last accepted weights that keeps
            # the loop inside, else the accepted weights themselves; the learning rate is kept
            step = {k: v.detach().clone() - self.safe[k] for k, v in self.actor.state_dict().items()}
            frac = 0.0
            for j in range(1, 5):
                with torch.no_grad():
                    self.actor.load_state_dict({k: self.safe[k] + step[k] * 0.5 ** j for k in step})
                if self.inside():
                    frac = 0.5 ** j
                    break
            with torch.no_grad():
                self.actor.load_state_dict({k: self.safe[k] + step[k] * frac for k in step})
            self.safe = {k: v.detach().clone() for k, v in self.actor.state_dict().items()}
            self.outcomes["part" if frac > 0 else "none"] += 1
            if self.rollbacks <= 20 or self.rollbacks % 50 == 0:
                self.log(f"[shield] update {updates}: loop radius {r:.4f} > {cfg.loop_radius_max}; kept "
                         f"{frac:g} of the step (shield {self.rollbacks})")
            return
        with torch.no_grad():
            self.actor.load_state_dict(self.safe)      # in place: the loss shares these tensors
        self.outcomes["rollback"] += 1
        if self.opt is not None:
            self.opt.state.clear()
            for g in self.opt.param_groups:
                g["lr"] *= 0.5
        lr = f", actor lr now {self.opt.param_groups[0]['lr']:.3g}" if self.opt is not None else ""
        self.log(f"[shield] update {updates}: loop radius {r:.4f} > {cfg.loop_radius_max}; back to the last "
                 f"accepted actor{lr} (rollback {self.rollbacks})")

    def summary(self) -> dict:
        """This run's steps across the bound (since the start or the last resume), by what became of
        them: {"across", "tangent", "part", "none", "rollback"} (see ``outcomes``)."""
        return {"across": self.rollbacks, **self.outcomes}

    def report(self) -> None:
        """One line on the log: how many steps crossed the bound and what the shield did with them."""
        o = self.outcomes
        self.log(f"[shield] steps across the loop bound {self.cfg.loop_radius_max}: {self.rollbacks}; "
                 f"the tangent projection kept the rest of {o['tangent']}, part was kept of {o['part']}, "
                 f"none of {o['none']}, back to the last accepted actor {o['rollback']}")


def critic_gradient_check(critic: Callable, plant: str = "fir", gamma: float = 0.95, reward_scale: float = 1.0,
                          explore_v: float = 0.1, steps: int = 3000, batch: int = 64, seed: int = 777,
                          past_actions: bool = False, observe: str = "sensors") -> dict:
    """How well ``critic(obs, action[, past drives]) -> Q`` knows the action gradient on an FIR plant.

    Runs ``batch`` rows of ``plant`` (``fir`` or ``perturbed:TIER:SEED``) under the training exciter for
    ``steps`` samples with white drives of ``explore_v`` V RMS and no controller (what a critic sees
    before the actor moves), and compares the critic's dQ/da at the visited (obs, action) with
    ``exact_action_gradient`` (times ``reward_scale``). Returns {"cos_per_sample": cosine over all
    samples, "cos_linear_actor": cosine of the two gradients projected on the observation
    (mean of g obs^T, (4, 200): the direction in which they move a linear actor's gain), per actuator
    "cos_linear_actor_per_actuator", and "magnitude_ratio" (critic / exact, RMS)}. 1 is perfect, 0 is
    no information, < 0 points uphill. ``observe="disturbance"``: the critic (and the projection) is
    given the internal-model observation (``agents.imc``, built with ``plant``'s own taps) instead of
    the sensors; the exact gradient is the same."""
    from plants.envs import make_env
    from plants.registry import make_plant

    weights = make_plant(plant).weights
    env = make_env(plant, batch_size=batch, scenario="noise", seed=seed, max_steps=10**9)
    rng = torch.Generator().manual_seed(seed)
    td = env.reset()
    observer = None
    if observe == "disturbance":
        from agents.imc import DisturbanceObserver

        observer = DisturbanceObserver(weights, batch)
        observer.reset_rows(np.arange(batch), td.get("observation").numpy())
    past = torch.zeros(batch, HISTORY * N_ACT)
    obs, act, ys, pasts = [], [], [], []
    for _ in range(steps):
        u = explore_v * torch.randn(batch, N_ACT, generator=rng)
        td.set("action", u)
        out, td = env.step_and_maybe_reset(td)
        if observer is not None:
            obs.append(torch.from_numpy(observer.observation()))
            observer.push(out.get(("next", "observation"))[:, :N_ACT].numpy(), u.numpy())
        else:
            obs.append(out.get("observation"))
        act.append(u)
        ys.append(out.get(("next", "observation"))[:, :N_ACT])
        pasts.append(past)
        past = torch.cat([u, past[:, :-N_ACT]], 1)
    exact = reward_scale * exact_action_gradient(weights, torch.stack(ys).double().numpy(), gamma)
    t = exact.shape[0]
    o = torch.stack(obs)[:t].reshape(-1, OBS_DIM)
    a = torch.stack(act)[:t].reshape(-1, N_ACT).requires_grad_(True)
    extra = [torch.stack(pasts)[:t].reshape(-1, HISTORY * N_ACT)] if past_actions else []
    grad, = torch.autograd.grad(critic(o, a, *extra).sum(), a)
    grad = grad.double().numpy().reshape(t, batch, N_ACT)

    def cos(x, y):
        return float((x * y).sum() / max(np.sqrt((x * x).sum() * (y * y).sum()), 1e-300))

    s = o.double().numpy().reshape(t, batch, OBS_DIM)
    m_exact = np.einsum("nba,nbs->as", exact, s)
    m_critic = np.einsum("nba,nbs->as", grad, s)
    return {"cos_per_sample": cos(grad, exact), "cos_linear_actor": cos(m_critic, m_exact),
            "cos_linear_actor_per_actuator": [cos(m_critic[i], m_exact[i]) for i in range(N_ACT)],
            "magnitude_ratio": float(np.sqrt((grad ** 2).mean() / max((exact ** 2).mean(), 1e-300))),
            "plant": plant, "gamma": gamma, "explore_v": explore_v, "samples": int(t * batch)}


# -- behaviour cloning warm start (the "bc_teacher" variant) ----------------------------------------
def teacher_rollout(teacher, plant: str, scenario: str, rows: int, steps: int, seed: int,
                    student: ActorMLP | None = None, probe_v: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Run controller ``teacher`` (an ``agents.base.Controller`` built for ``rows``) in the loop on
    ``plant`` under ``scenario`` and record what the actor would see and what the teacher commands.

    With ``student``, rows r >= rows // 2 are driven by the student (DAgger): the teacher still labels
    every row, and a teacher that keeps its applied-drive history (``s_hist``, LQG) is told the drives
    actually applied. ``probe_v``: RMS (V) of white noise added to every applied drive (the teacher is
    told), so the observations span more than the exciter's narrow band and the student learns the
    teacher's response out of band too (without it the student's out-of-band gain is unconstrained and
    its loop can go unstable). Returns (obs (rows*steps, 200) float32 V, teacher drives (rows*steps, 4) float32 V,
    clipped to +-2 V)."""
    from plants.registry import make_plant
    from plants.scenarios import make_scenario

    p = make_plant(plant, batch_size=rows, seed=seed)
    x0 = make_scenario(scenario).drive(steps, p.fs_hz, seed=seed, batch=rows)
    p.reset()
    teacher.reset(rows)
    hist = np.zeros((rows, HISTORY, 4))
    y = np.zeros((rows, 4))
    obs = np.zeros((steps, rows, OBS_DIM), np.float32)
    lab = np.zeros((steps, rows, N_ACT), np.float32)
    drive = np.zeros((rows, 5))
    half = rows // 2
    probe = np.random.default_rng([seed, 0x9B0]).standard_normal((steps, rows, N_ACT)) * probe_v
    for k in range(steps):
        hist[:, 1:] = hist[:, :-1]
        hist[:, 0] = y
        o = hist.reshape(rows, OBS_DIM).astype(np.float32)
        u_t = np.clip(np.asarray(teacher.step(y.copy(), None), dtype=np.float64), -2.0, 2.0)
        applied = u_t.copy()
        if student is not None:
            with torch.no_grad():
                applied[half:] = student(torch.from_numpy(o[half:])).numpy()
        if probe_v:
            applied = np.clip(applied + probe[k], -2.0, 2.0)
        if (student is not None or probe_v) and hasattr(teacher, "s_hist"):
            teacher.s_hist.window()[:, 0] = applied
        obs[k], lab[k] = o, u_t
        drive[:, 0] = x0[:, k]
        drive[:, 1:] = applied
        y = np.nan_to_num(np.clip(p.step(drive), -50.0, 50.0))
    return obs.reshape(-1, OBS_DIM), lab.reshape(-1, N_ACT)


def embed_linear_map(actor: ActorMLP, obs: np.ndarray, drives: np.ndarray, scale: float, ridge: float = 0.0) -> float:
    """Set ``actor`` (hidden widths >= 200) so that actor(obs) ~= obs @ K, with K the least-squares
    map (200, 4) from ``obs`` (N, 200) V to ``drives`` (N, 4) V: layer 1 = scale * [I; 0], layers 2..
    = [I 0; 0 0] (the tanh units stay near-linear), output = K^T / (2 * scale * obs_scale), so that
    2 tanh(.) ~= the teacher. Biases 0. Returns the relative residual of the least-squares fit."""
    if ridge > 0:   # relative to the mean observation power: keeps K small where the lags are collinear
        gram = obs.T @ obs
        k = np.linalg.solve(gram + ridge * np.trace(gram) / gram.shape[0] * np.eye(gram.shape[0]), obs.T @ drives)
    else:
        k, *_ = np.linalg.lstsq(obs, drives, rcond=None)
    res = float(((obs @ k - drives) ** 2).sum() / max((drives ** 2).sum(), 1e-30))
    lin = [m for m in actor.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for i, layer in enumerate(lin[:-1]):
            layer.weight.zero_()
            layer.bias.zero_()
            n_in = layer.weight.shape[1]
            eye = torch.eye(min(layer.weight.shape[0], n_in), OBS_DIM if i == 0 else n_in)
            layer.weight[:eye.shape[0], :eye.shape[1]] = eye * (scale if i == 0 else 1.0)
        out = lin[-1]
        out.weight.zero_()
        out.bias.zero_()
        out.weight[:, :OBS_DIM] = torch.from_numpy(k.T / (actor.action_scale_v * scale * actor.obs_scale)).float()
    return res


def behaviour_clone(actor: ActorMLP, cfg, log: Callable[[str], None] | None = None) -> dict:
    """Warm-start ``actor`` in place by regression (MSE, volts) onto the actions of controller
    ``cfg.bc_teacher`` (designed on the ``cfg.bc_model`` model) on ``cfg.plant`` under ``cfg.scenario``
    (the training exciter): one teacher-driven round, then ``cfg.bc_dagger_rounds`` DAgger rounds.
    Exciter seeds 5000+ (never the evaluation seeds). Biases stay 0 unless ``cfg.actor_bias``.
    Returns a summary dict for the provenance."""
    from agents.base import DesignContext
    from agents.registry import make_controller

    log = log or (lambda m: print(m, file=sys.stderr))
    t0 = time.perf_counter()
    bc_plant = getattr(cfg, "bc_plant", "") or cfg.plant
    ctx = DesignContext(model=cfg.bc_model, plant=bc_plant, scenario=cfg.scenario, batch_size=cfg.bc_rows,
                        seed=5000 + cfg.seed, options=dict(getattr(cfg, "bc_teacher_options", {}) or {}))
    teacher = make_controller(cfg.bc_teacher, ctx)
    params = [p for n, p in actor.named_parameters() if cfg.actor_bias or not n.endswith("bias")]
    opt = torch.optim.Adam(params, lr=cfg.bc_lr)
    gen = torch.Generator().manual_seed(cfg.seed + 4242)
    obs_all, lab_all, rounds = [], [], []
    for rnd in range(1 + int(cfg.bc_dagger_rounds)):
        o, l = teacher_rollout(teacher, bc_plant, cfg.scenario, cfg.bc_rows, cfg.bc_steps,
                               5000 + cfg.seed + 100 * rnd, student=(actor.eval() if rnd else None),
                               probe_v=cfg.bc_probe_v)
        actor.train()
        obs_all.append(torch.from_numpy(o))
        lab_all.append(torch.from_numpy(l))
        obs, lab = torch.cat(obs_all), torch.cat(lab_all)
        n = obs.shape[0]
        if cfg.bc_method == "lsq-embed" and min(actor.hidden) >= OBS_DIM:
            lsq = embed_linear_map(actor, obs.double().numpy(), lab.double().numpy(), cfg.bc_embed_scale,
                                   getattr(cfg, "bc_ridge", 0.0))
            with torch.no_grad():
                mse0 = float(((actor(obs) - lab) ** 2).mean())
            log(f"[bc {cfg.bc_teacher}] least-squares map: relative residual {lsq:.3g}; embedded MSE {mse0:.3g} V^2")
        elif cfg.bc_method not in ("lsq-embed", "regression"):
            raise BadInput(f"bc_method must be 'lsq-embed' or 'regression', got {cfg.bc_method!r}")
        tot = float("nan")
        for ep in range(int(cfg.bc_epochs)):
            perm = torch.randperm(n, generator=gen)
            tot = 0.0
            for i in range(0, n, 512):
                idx = perm[i:i + 512]
                loss = ((actor(obs[idx]) - lab[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                tot += float(loss.detach()) * idx.numel()
        with torch.no_grad():
            mse = float(((actor(obs) - lab) ** 2).mean())
        rounds.append({"round": rnd, "samples": int(n), "mse_v2": mse, "teacher_rms_v": float(lab.pow(2).mean().sqrt())})
        log(f"[bc {cfg.bc_teacher}] round {rnd}: {n} samples, MSE {mse:.3g} V^2 "
            f"(teacher drive RMS {rounds[-1]['teacher_rms_v']:.3g} V), {time.perf_counter() - t0:.0f} s")
    actor.eval()
    ev = quick_eval(actor, cfg.eval_plant, "sim1", cfg.eval_seconds)
    log(f"[bc {cfg.bc_teacher}] cloned actor on sim1: RMS red {np.round(ev['rms_red_pct'], 1).tolist()} %, "
        f"worst PSD-peak red {ev['worst_psd_pct']:.1f} %")
    return {"teacher": cfg.bc_teacher, "teacher_options": dict(ctx.options), "teacher_model": cfg.bc_model,
            "plant": bc_plant, "scenario": cfg.scenario, "rounds": rounds,
            "wall_s": round(time.perf_counter() - t0, 1), "sim1_quick_eval": ev}

# -- checkpoints --------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, agent: str, cfg, modules: dict[str, Any], extra: dict) -> None:
    """Write a training checkpoint atomically: the config, the state of every module/optimizer, counters."""
    from plants.fileio import atomic_write_bytes

    payload = {"format": CKPT_FORMAT, "agent": agent, "config": dataclasses.asdict(cfg),
               "state": {k: v.state_dict() for k, v in modules.items()}, "extra": extra}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path, agent: str | None = None) -> dict:
    """Read a training checkpoint; a missing, truncated or foreign file, or one of another agent,
    raises ``BadInput``."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = (str(exc).splitlines() or [""])[0][:100]   # an empty file's error has no text
        raise BadInput(f"{path}: not a readable checkpoint ({type(exc).__name__}{': ' if first else ''}{first})") from None
    if not isinstance(payload, dict) or payload.get("format") != CKPT_FORMAT:
        raise BadInput(f"{path}: not an avcbench training checkpoint (expected format {CKPT_FORMAT!r})")
    if agent is not None and payload.get("agent") != agent:
        raise BadInput(f"{path}: checkpoint of agent {payload.get('agent')!r}, not {agent!r}")
    return payload


def run_stem(ckpt: str | Path) -> Path:
    """The name a run's side files are built on: ``X.ckpt`` or ``X.pt`` -> ``X``; any other name whole.
    A dot inside a name (``ddpg-g0.99-s0``) is part of it: ``Path.with_suffix`` would take ``.99-s0``
    for a suffix, and two runs named ``ddpg-g0.99-s0`` and ``ddpg-g0.999-s0`` would write one curve."""
    ckpt = Path(ckpt)
    return ckpt.with_suffix("") if ckpt.suffix in (".ckpt", ".pt") else ckpt


def actor_file_for(ckpt: str | Path) -> Path:
    """The actor file written beside a checkpoint: ``X.ckpt`` -> ``X.pt`` (``X.pt`` -> ``X.actor.pt``;
    any other name gets ``.pt`` appended)."""
    ckpt = Path(ckpt)
    if ckpt.suffix == ".pt":
        return ckpt.with_name(f"{run_stem(ckpt).name}.actor.pt")
    return ckpt.with_name(f"{run_stem(ckpt).name}.pt")


def curve_files_for(ckpt: str | Path) -> tuple[Path, Path]:
    """The learning curve written beside a checkpoint: ``X.ckpt`` -> ``X.curve.csv``, ``X.curve.png``."""
    stem = run_stem(ckpt)
    return stem.with_name(f"{stem.name}.curve.csv"), stem.with_name(f"{stem.name}.curve.png")


# -- learning curve -----------------------------------------------------------------------------
CURVE_FIELDS = ["plant_steps", "wall_s", "episode_return", "mean_reward_scaled", "loss_actor", "loss_critic",
                "sim1_worst_psd_pct", "sim1_worst_rms_pct"]


class Curve:
    """Learning curve rows -> CSV and PNG (the paper's Figure 7: return per episode)."""

    def __init__(self, rows: list | None = None):
        self.rows: list[dict] = list(rows or [])
        self._drawn: tuple | None = None      # (png path, rows drawn): what the last PNG shows

    def add(self, **row) -> None:
        self.rows.append({k: row.get(k, "") for k in CURVE_FIELDS})

    def write(self, ckpt: str | Path) -> tuple[Path, Path]:
        """Write the curve beside the checkpoint ``ckpt`` (``curve_files_for``). The PNG is redrawn only
        when it would change (new rows, another path, or the file gone): drawing it costs ~0.4-0.7 s."""
        from plants.fileio import atomic_path, atomic_write_text

        sio = io.StringIO()
        w = csv.DictWriter(sio, fieldnames=CURVE_FIELDS)
        w.writeheader()
        for r in self.rows:
            w.writerow(r)
        csv_path, png_path = curve_files_for(ckpt)
        atomic_write_text(csv_path, sio.getvalue())
        if self._drawn == (png_path, len(self.rows)) and png_path.is_file():
            return csv_path, png_path
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
        tr = [r for r in self.rows if r["mean_reward_scaled"] != ""]
        if tr:
            ax[0].plot([r["plant_steps"] / 1e6 for r in tr], [r["mean_reward_scaled"] for r in tr], ".-",
                       label="mean reward per step (scaled; -1 = uncontrolled)")
        ep = [r for r in self.rows if r["episode_return"] != ""]
        if ep:
            ax0b = ax[0].twinx()
            ax0b.plot([r["plant_steps"] / 1e6 for r in ep], [r["episode_return"] for r in ep], "o", color="C1")
            ax0b.set_ylabel("episode return (V^2, unscaled)", color="C1")
        ax[0].set_xlabel("plant-steps (millions)")
        ax[0].set_ylabel("mean reward per step (scaled)")
        if tr:
            ax[0].legend(fontsize=8)
        ax[0].set_title("learning curve (training exciter)")
        ev = [r for r in self.rows if r["sim1_worst_psd_pct"] != ""]
        if ev:
            xs = [r["plant_steps"] / 1e6 for r in ev]
            ax[1].plot(xs, [r["sim1_worst_psd_pct"] for r in ev], "o-", label="worst PSD-peak reduction")
            ax[1].plot(xs, [r["sim1_worst_rms_pct"] for r in ev], "s-", label="worst RMS reduction")
            ax[1].axhline(62.24, color="gray", ls=":", label="paper worst PSD cell")
            ax[1].legend(fontsize=8)
        ax[1].set_xlabel("plant-steps (millions)")
        ax[1].set_ylabel("sim1 reduction (%)")
        ax[1].set_title("periodic sim1 evaluation")
        fig.tight_layout()
        with atomic_path(png_path) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        self._drawn = (png_path, len(self.rows))
        return csv_path, png_path


# -- progress -----------------------------------------------------------------------------------
class Progress:
    """tqdm bar on stderr: return, steps/s, updates/s, ETA (over plant-steps)."""

    def __init__(self, total: int, initial: int = 0, disable: bool = False, desc: str = "train"):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, unit="step", unit_scale=True, file=sys.stderr,
                        disable=disable, desc=desc, dynamic_ncols=True, mininterval=1.0)
        self.t0, self.s0, self.u0 = time.perf_counter(), initial, 0

    def update(self, steps: int, done_steps: int, updates: int, ret: float | None, extra: str = "") -> None:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        if ret is not None:
            self.last_ret = ret
        r = getattr(self, "last_ret", None)
        head = f"return={r:.4g} " if r is not None else ""
        self.bar.set_postfix_str(f"{head}steps/s={(done_steps - self.s0) / dt:.3g} "
                                 f"updates/s={(updates - self.u0) / dt:.3g} {extra}", refresh=False)
        self.bar.update(steps)

    def close(self) -> None:
        self.bar.close()


# -- the batched collection loop shared by the off-policy agents ----------------------------------
@dataclass
class Collect:
    """Steps the batched env with a behaviour policy and tracks per-row episode returns."""

    env: Any
    td: Any = None
    ep_return: torch.Tensor | None = None
    finished: list = field(default_factory=list)   # unscaled returns of finished episodes
    past_actions: bool = False                     # also record the last 50 applied drives
    past: torch.Tensor | None = None
    observer: Any = None                           # agents.imc.DisturbanceObserver: observe d^, not y

    def start(self) -> None:
        self.td = self.env.reset()
        b = self.env.batch_size[0]
        self.ep_return = torch.zeros(b)
        self.past = torch.zeros(b, HISTORY * N_ACT)
        if self.observer is not None:
            self.observer.reset(b)
            self.observer.reset_rows(np.arange(b), self.td.get("observation").numpy())
            self.td.set("observation", torch.from_numpy(self.observer.observation()))

    def step(self, action: torch.Tensor):
        """Apply ``action`` (B, 4) V; returns the transition TensorDict (B,) with its ``next`` entry
        (and ``past_actions`` / ("next", "past_actions"), newest first, when recorded)."""
        self.td.set("action", action)
        out, self.td = self.env.step_and_maybe_reset(self.td)
        r = out.get(("next", "reward")).squeeze(-1)
        self.ep_return += r
        done = out.get(("next", "done")).squeeze(-1)
        if self.observer is not None:
            # the env's observations are views of its ring: replaced here, never written into
            y_new = out.get(("next", "observation"))[:, :4].numpy()   # lag 0: y(n), answering the action
            out.set(("next", "observation"), torch.from_numpy(self.observer.push(y_new, action.numpy())))
            if bool(done.any()):
                rows = done.nonzero().squeeze(-1).numpy()
                self.observer.reset_rows(rows, self.td.get("observation")[done].numpy())
            self.td.set("observation", torch.from_numpy(self.observer.observation()))
        if self.past_actions:
            nxt = torch.cat([action, self.past[:, :-N_ACT]], 1)
            out.set("past_actions", self.past)
            out.set(("next", "past_actions"), nxt)
            self.past = nxt.clone()
            self.past[done] = 0.0   # a new episode starts without control
        if bool(done.any()):
            self.finished.extend(self.ep_return[done].tolist())
            self.ep_return[done] = 0
        return out

    def pop_returns(self) -> float | None:
        if not self.finished:
            return None
        v = float(np.mean(self.finished))
        self.finished.clear()
        return v


def provenance(agent: str, cfg, wall_s: float, plant_steps: int, command: str | None = None, **more) -> dict:
    """The provenance dict stored in a shipped actor file (git-free)."""
    import platform

    return {"agent": agent, "command": command or " ".join(["avcbench"] + sys.argv[1:]), "seed": int(cfg.seed),
            "plant": cfg.plant, "scenario": cfg.scenario, "wall_time_s": round(float(wall_s), 1),
            "plant_steps": int(plant_steps), "torch": str(torch.__version__), "python": platform.python_version(),
            "threads": int(cfg.threads), "machine": machine_info(), "config": dataclasses.asdict(cfg), **more}


def run_off_policy(agent: str, cfg, parts: dict, update: Callable[[Any], dict], out: str | Path,
                   resume: bool = False, progress: bool = True, log: Callable[[str], None] | None = None,
                   rerun: str | None = None) -> dict:
    """The batched off-policy loop shared by ddpg, td3 and sac.

    ``parts``: {"actor": ActorMLP (the deterministic actor that ships), "behaviour": obs (B,200) ->
    action (B,4) V (exploration included; no grad), "modules": {name: module/optimizer to checkpoint},
    "noise": BandNoise or None, "update_count": [int], the counter ``update`` keeps (set to the
    checkpoint's count on resume)}. ``update(batch)`` does one gradient step and returns float losses
    {"actor": .., "critic": ..}. Writes ``out`` (training checkpoint), the actor file beside it
    (``actor_file_for(out)``) and the learning curve (CSV, PNG). Returns a summary dict."""
    from agents.mlp import save_actor

    out = Path(out)
    log = log or (lambda m: print(m, file=sys.stderr))
    actor: ActorMLP = parts["actor"]
    modules: dict = parts["modules"]
    noise: BandNoise | None = parts.get("noise")
    steps, updates, wall_before = 0, 0, float(parts.get("pre_wall_s", 0.0))
    curve = Curve()
    best = {"score": -math.inf, "state": None, "eval": None, "steps": 0}
    evals: list = []
    time_to_threshold = None
    scale = None
    if resume:
        ck = load_checkpoint(out, agent)
        for k, m in modules.items():
            m.load_state_dict(ck["state"][k])
        ex = ck["extra"]
        parts.setdefault("provenance", ex.get("provenance", {}))
        steps, updates, wall_before, scale = ex["steps"], ex["updates"], ex["wall_s"], ex["reward_scale"]
        curve = Curve(ex["curve"])
        best = ex["best"]
        evals = ex["evals"]
        time_to_threshold = ex.get("time_to_threshold")
        if noise is not None:
            noise.load_state_dict(ex["noise"])
        torch.set_rng_state(ex["torch_rng"])
        if "update_count" in parts:   # the agent's own counter: the warm-up and TD3's delay go on, not restart
            parts["update_count"][0] = updates
        log(f"resumed {out} at {steps} plant-steps (the replay buffer starts empty again)")
    if scale is None:
        scale = resolve_reward_scale(cfg)
    env = make_train_env(cfg)
    if resume:
        env.set_seed(cfg.seed + steps)
    col = Collect(env, past_actions=bool(getattr(cfg, "critic_past_actions", False)),
                  observer=make_observer(cfg, actor))
    col.start()
    n_step = int(getattr(cfg, "n_step", 1))
    rb = make_replay_buffer(cfg.buffer_size, cfg.batch_size, n_step, cfg.gamma)
    pending: list = []   # n-step: transitions waiting to be stored as one (B, T) chunk
    b = cfg.num_envs
    bar = Progress(cfg.total_steps, steps, disable=not progress, desc=agent)
    t0 = time.perf_counter()
    last_ckpt = t0
    next_curve = next_multiple(steps, cfg.curve_every_steps)
    next_eval = next_multiple(steps, cfg.eval_every_steps)
    losses: dict = {}
    rr = RerunCurve(agent, rerun) if rerun else None

    def wall() -> float:
        return wall_before + time.perf_counter() - t0

    def checkpoint() -> None:
        save_checkpoint(out, agent, cfg, modules, {
            "steps": steps, "updates": updates, "wall_s": wall(), "reward_scale": scale, "curve": curve.rows,
            "best": best, "evals": evals, "noise": noise.state_dict() if noise is not None else None,
            "torch_rng": torch.get_rng_state(), "time_to_threshold": time_to_threshold,
            "provenance": parts.get("provenance", {})})

    def write_actor() -> dict:
        state = best["state"] if (cfg.select != "final" and best["state"] is not None) else None
        with torch.random.fork_rng(devices=[]):   # a fresh module draws init weights: keep the run's RNG
            shipped = make_actor(cfg)
        shipped.load_state_dict(state if state is not None else actor.state_dict())
        shipped.observe, shipped.observe_model = actor.observe, actor.observe_model
        warm = getattr(cfg, "critic_warmup_updates", 0)
        sel_upd = best.get("updates", 0) if state is not None else updates
        prov = provenance(agent, cfg, wall(), steps, selected=("final" if state is None else selection_text(cfg, best)),
                          updates_at_selection=int(sel_upd), actor_moved_by_rl=bool(sel_upd > warm),
                          selected_eval=best["eval"] if state is not None else (evals[-1][1] if evals else None),
                          time_to_threshold=time_to_threshold, time_to_tables=time_to_tables(evals, curve.rows),
                          **parts.get("provenance", {}))
        save_actor(actor_file_for(out), shipped, agent, prov)
        curve.write(out)
        return prov

    if getattr(cfg, "loop_linearise_at", "zero") != "zero":
        raise BadInput(f"loop_linearise_at={cfg.loop_linearise_at!r} is PPO's (its rollouts hold the current "
                       f"loop's observations); {agent} linearises at 'zero'")
    shield = StabilityShield(actor, parts["modules"].get("opt_actor"), cfg, log) \
        if getattr(cfg, "loop_radius_max", 0.0) else None
    cross_row = bool(getattr(cfg, "cross_row_reward", False))
    if cross_row:
        require_groups(cfg, "cross_row_reward")
    recent: list = []
    try:
        while steps < cfg.total_steps and not (cfg.max_wall_s and wall() >= cfg.max_wall_s):
            with torch.no_grad():
                action = parts["behaviour"](col.td.get("observation"))
            tr = col.step(action)
            keys = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
                    ("next", "terminated")] + (["past_actions", ("next", "past_actions")] if col.past_actions else [])
            batch_td = tr.select(*keys).clone()
            r_v2 = batch_td.get(("next", "reward"))
            if cfg.effort_weight:
                r_v2 = r_v2 - cfg.effort_weight * action.pow(2).sum(-1, keepdim=True)
            recent.append(float(r_v2.mean()) * scale)
            if cross_row:
                r_v2 = leave_one_out(r_v2, cfg.exciter_groups)
            batch_td.set(("next", "reward"), r_v2 * scale)
            if n_step <= 1:
                rb.extend(batch_td)
            else:
                pending.append(batch_td)
                if len(pending) >= n_step:
                    rb.extend(torch.stack(pending, dim=1))
                    pending.clear()
            steps += b
            if steps >= cfg.learning_starts and len(rb) > 0:
                for _ in range(cfg.updates_per_step):
                    losses = update(rb.sample())
                    updates += 1
                    if shield is not None:
                        shield.check(updates)
            ret = col.pop_returns()
            bar.update(b, steps, updates, ret)
            if steps >= next_curve:
                next_curve = next_multiple(steps, cfg.curve_every_steps)
                curve.add(plant_steps=steps, wall_s=round(wall(), 2), episode_return=("" if ret is None else ret),
                          mean_reward_scaled=float(np.mean(recent)), loss_actor=losses.get("actor", ""),
                          loss_critic=losses.get("critic", ""))
                recent.clear()
                if rr is not None:
                    rr.log("train/mean_reward_scaled", steps, curve.rows[-1]["mean_reward_scaled"])
            if steps >= next_eval:
                next_eval = next_multiple(steps, cfg.eval_every_steps)
                if shield is not None and updates > getattr(cfg, "critic_warmup_updates", 0):
                    shield.enforce(updates)   # what is evaluated, and may be selected, is inside the bound
                actor.eval()
                ev = quick_eval(actor, cfg.eval_plant, "sim1", cfg.eval_seconds)
                if cfg.eval_plant == "fir" and actor.observe == "sensors":
                    ev["loop"] = linear_loop_radius(actor)
                if getattr(cfg, "select_plant", ""):
                    ev["select"] = select_eval(actor, cfg)
                actor.train()
                evals.append((steps, ev))
                curve.add(plant_steps=steps, wall_s=round(wall(), 2), sim1_worst_psd_pct=ev["worst_psd_pct"],
                          sim1_worst_rms_pct=ev["worst_rms_pct"])
                score = selection_score(ev)
                if time_to_threshold is None and ev["stable"] and ev["worst_psd_pct"] >= 62.24 and min(ev["rms_red_pct"]) >= 49.1:
                    time_to_threshold = {"wall_s": round(wall(), 1), "plant_steps": steps}
                if score > best["score"]:
                    best = {"score": score, "state": {k: v.clone() for k, v in actor.state_dict().items()},
                            "eval": ev, "steps": steps, "updates": updates}
                sel = ev.get("select")
                bar.bar.write(f"[{agent}] {steps / 1e6:.2f} M steps, {wall():.0f} s: sim1 RMS red "
                              f"{np.round(ev['rms_red_pct'], 1).tolist()} %, worst PSD-peak red "
                              f"{ev['worst_psd_pct']:.1f} %" + ("" if "loop" not in ev else
                              f"; linearised loop radius {ev['loop']['radius']:.4f} at {ev['loop']['frequency_hz']:.1f} Hz, "
                              f"|J| {ev['loop']['gain_norm']:.3g}") + ("" if sel is None else
                              f"; {cfg.select_plant} worst member: PSD-peak {sel['worst_member_psd_pct']:.1f} %, "
                              f"RMS {sel['worst_member_rms_pct']:.1f} %" + select_loop_text(sel)), file=sys.stderr)
                if rr is not None:
                    rr.log("eval/sim1_worst_psd_pct", steps, ev["worst_psd_pct"])
            if time.perf_counter() - last_ckpt >= cfg.checkpoint_every_s:
                checkpoint()
                write_actor()
                last_ckpt = time.perf_counter()
    finally:
        bar.close()
        if rr is not None:
            rr.close()
    checkpoint()
    prov = write_actor()
    if shield is not None:
        shield.report()
    return run_summary(agent, out, steps, updates, wall(), scale, time_to_threshold, best, evals, prov, shield,
                       curve.rows)


def meets_paper_tables(ev: dict) -> bool:
    """Whether a ``quick_eval`` of sim1 meets every cell of the paper's Tables 1 and 2 (quoted): each
    sensor's RMS reduction and each (sensor, tone) PSD-peak reduction at least the paper's, loop stable."""
    if not ev.get("stable", False) or np.shape(ev.get("psd_red_pct")) != (4, 3):
        return False
    rms_ok = all(r >= t for r, t in zip(ev["rms_red_pct"], PAPER_SIM1_RMS_RED_PCT))
    return rms_ok and all(p >= t for row, trow in zip(ev["psd_red_pct"], PAPER_SIM1_PEAK_RED_PCT)
                          for p, t in zip(row, trow))


def time_to_tables(evals: list, curve_rows: list) -> dict | None:
    """The first periodic evaluation (``evals``: [(plant_steps, quick_eval dict)]) that meets every cell
    of Tables 1 and 2 (``meets_paper_tables``), as {"plant_steps", "wall_s"} (the wall time from the
    learning curve's row of that evaluation), or None."""
    wall = {r["plant_steps"]: r["wall_s"] for r in curve_rows if r.get("sim1_worst_psd_pct", "") != ""}
    for steps, ev in evals:
        if meets_paper_tables(ev):
            return {"plant_steps": int(steps), "wall_s": wall.get(steps)}
    return None


def run_summary(agent: str, out, steps: int, updates: int, wall_s: float, scale: float, time_to_threshold,
                best: dict, evals: list, prov: dict, shield: "StabilityShield | None", curve_rows: list = ()) -> dict:
    """What every agent's ``train`` returns (``avcbench train --json``): files, counters, rates, the
    best and the last periodic evaluation, the selection, the shield's count, and when the periodic
    evaluations first met the worst cells of the paper's tables (``time_to_threshold``: worst PSD-peak
    >= 62.24 %, every RMS >= 49.1 %) and every cell of them (``time_to_tables``)."""
    return {"agent": agent, "checkpoint": str(out), "actor_file": str(actor_file_for(out)), "plant_steps": steps,
            "updates": updates, "wall_s": wall_s, "steps_per_s": steps / max(wall_s, 1e-9),
            "updates_per_s": updates / max(wall_s, 1e-9), "reward_scale": scale, "time_to_threshold": time_to_threshold,
            "time_to_tables": time_to_tables(evals, list(curve_rows)),
            "best_eval": best["eval"], "final_eval": evals[-1][1] if evals else None, "selected": prov["selected"],
            "shield": shield.summary() if shield is not None else None}


def select_eval(actor: ActorMLP, cfg) -> dict | None:
    """The robust selection's runs of a periodic evaluation: ``quick_eval`` of ``select_members`` members
    of ``cfg.select_plant`` (None without one), with ``select_loop_radius_max``, also the actor's obs = 0
    loop on that model as "loop" and whether it is inside the bound as "loop_ok"."""
    if not getattr(cfg, "select_plant", ""):
        return None
    sel = quick_eval(actor, cfg.select_plant, "sim1", cfg.eval_seconds, batch=int(cfg.select_members))
    if getattr(cfg, "select_loop_radius_max", 0.0):
        from plants.registry import design_model_weights

        sel["loop"] = linear_loop_radius(actor, weights=design_model_weights(cfg.select_plant))
        sel["loop_ok"] = bool(sel["loop"]["radius"] <= cfg.select_loop_radius_max)
    return sel


def select_loop_text(sel: dict) -> str:
    """The progress line's note of the loop on the selection model ("" when not checked)."""
    if "loop" not in sel:
        return ""
    return (f", loop radius there {sel['loop']['radius']:.5f} at {sel['loop']['frequency_hz']:.1f} Hz"
            + ("" if sel["loop_ok"] else " (not eligible)"))


def selection_text(cfg, best: dict) -> str:
    """The provenance's ``selected`` line for the periodic evaluation kept in ``best``."""
    if not getattr(cfg, "select_plant", ""):
        return f"best sim1 worst PSD-peak reduction at {best['steps']} plant-steps"
    loop = (f", its obs = 0 loop on {cfg.select_plant} inside {cfg.select_loop_radius_max}"
            if getattr(cfg, "select_loop_radius_max", 0.0) else "")
    return (f"best min({cfg.eval_plant} sim1 worst PSD-peak, worst member of {cfg.select_members} {cfg.select_plant} "
            f"members 1000+){loop} at {best['steps']} plant-steps")


def selection_score(ev: dict) -> float:
    """Score of one periodic evaluation (higher is better; -inf: not eligible).

    Nominal (``ev`` from ``quick_eval`` alone): the worst PSD-peak cell, eligible when stable and every
    RMS reduction is > 0. Robust (``ev["select"]`` holds a ``quick_eval`` of the selection members):
    min(that nominal score, the worst member's worst PSD-peak cell, the worst member's worst RMS cell),
    eligible when both runs are stable (and, where checked, the loop on the selection model is inside
    its bound: ``sel["loop_ok"]``). Either way, an actor whose loop the training's shield found outside
    its bound (``ev["shield_ok"]`` False) is not eligible."""
    if not ev["stable"] or min(ev["rms_red_pct"]) <= 0 or not ev.get("shield_ok", True):
        return -math.inf
    score = ev["worst_psd_pct"]
    sel = ev.get("select")
    if sel is not None:
        if not sel["stable"] or not sel.get("loop_ok", True):
            return -math.inf
        score = min(score, sel["worst_member_psd_pct"], sel["worst_member_rms_pct"])
    return float(score)


class RerunCurve:
    """``avcbench train --rerun FILE``: the learning curve as rerun scalars on the ``plant_steps``
    timeline, written to a temporary file beside FILE and renamed at ``close`` (also after Ctrl-C)."""

    def __init__(self, agent: str, path: str | Path):
        import rerun as rr

        self.rr, self.path = rr, Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.part")
        self.rec = rr.RecordingStream(f"avcbench-train-{agent}")
        self.rec.save(str(self.tmp))

    def log(self, entity: str, steps: int, value: float) -> None:
        self.rec.set_time("plant_steps", sequence=int(steps))
        self.rec.log(entity, self.rr.Scalars(float(value)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        os.replace(self.tmp, self.path)


def periodic_eval(agent: str, actor: ActorMLP, cfg, steps: int, wall_s: float, evals: list, curve: Curve,
                  best: dict, time_to_threshold, write: Callable[[str], None], rr: "RerunCurve | None" = None,
                  shield: "StabilityShield | None" = None) -> tuple[dict, Any]:
    """The on-policy agents' (ppo, reinforce) periodic sim1 evaluation of ``actor``: ``quick_eval`` (and
    on `fir` its obs = 0 loop), appended to ``evals`` and the curve, one line to ``write``, a scalar to
    ``rr``. Returns (best, time_to_threshold), updated: the best stable actor that lowers every RMS, by
    its worst PSD-peak cell, and the first evaluation with worst peak >= 62.24 % and every RMS >= 49.1 %
    (the paper's worst cells of Tables 2 and 1). With ``cfg.select_plant`` the best is kept by the
    robust score of ``selection_score`` (also ``select_members`` runs on that plant). With ``shield``, the
    actor is checked against its bound too: the shield checks every few updates, so an evaluated actor
    can lie past it, and such an actor is not selected (the check undoes nothing)."""
    ev = quick_eval(actor, cfg.eval_plant, "sim1", cfg.eval_seconds)
    if shield is not None:
        ev["shield_ok"] = shield.inside()
    if cfg.eval_plant == "fir":
        ev["loop"] = linear_loop_radius(actor)
    if getattr(cfg, "select_plant", ""):
        ev["select"] = select_eval(actor, cfg)
    evals.append((steps, ev))
    curve.add(plant_steps=steps, wall_s=round(wall_s, 2), sim1_worst_psd_pct=ev["worst_psd_pct"],
              sim1_worst_rms_pct=ev["worst_rms_pct"])
    score = selection_score(ev)
    nominal = ev["stable"] and min(ev["rms_red_pct"]) > 0
    if time_to_threshold is None and nominal and ev["worst_psd_pct"] >= 62.24 and min(ev["rms_red_pct"]) >= 49.1:
        time_to_threshold = {"wall_s": round(wall_s, 1), "plant_steps": steps}
    if score > best["score"]:
        best = {"score": score, "state": {k: v.clone() for k, v in actor.state_dict().items()}, "eval": ev, "steps": steps}
    write(f"[{agent}] {steps / 1e6:.2f} M steps: sim1 RMS red {np.round(ev['rms_red_pct'], 1).tolist()} %, "
          f"worst PSD-peak red {ev['worst_psd_pct']:.1f} %" + ("" if "loop" not in ev else
          f"; linearised loop radius {ev['loop']['radius']:.4f} at {ev['loop']['frequency_hz']:.1f} Hz") +
          ("" if "select" not in ev else f"; {cfg.select_plant} worst member: PSD-peak "
           f"{ev['select']['worst_member_psd_pct']:.1f} %, RMS {ev['select']['worst_member_rms_pct']:.1f} %"
           + select_loop_text(ev["select"])) + ("" if ev.get("shield_ok", True) else
          f"; past the shield's bound {cfg.loop_radius_max} (not eligible)"))
    if rr is not None:
        rr.log("eval/sim1_worst_psd_pct", steps, ev["worst_psd_pct"])
    return best, time_to_threshold


def write_run(out: str | Path, agent: str, cfg, modules: dict, extra: dict, actor: ActorMLP, best: dict, curve: Curve,
              wall_s: float, steps: int, time_to_threshold, **more) -> dict:
    """An on-policy run's files: the checkpoint (``modules`` and ``extra``), the actor file (the best
    periodic evaluation's weights unless ``cfg.select`` is "final") and the learning curve. Returns the
    actor file's provenance (``more`` added to it)."""
    from agents.mlp import save_actor

    save_checkpoint(out, agent, cfg, modules, extra)
    with torch.random.fork_rng(devices=[]):   # a fresh module draws init weights: keep the run's RNG
        shipped = make_actor(cfg)
    use_best = cfg.select != "final" and best["state"] is not None
    shipped.load_state_dict(best["state"] if use_best else actor.state_dict())
    prov = provenance(agent, cfg, wall_s, steps, selected=(selection_text(cfg, best) if use_best else "final"),
                      time_to_threshold=time_to_threshold,
                      time_to_tables=time_to_tables(extra.get("evals", []), curve.rows), **more)
    save_actor(actor_file_for(out), shipped, agent, prov)
    curve.write(out)
    return prov


def act(actor: ActorMLP, obs) -> np.ndarray:
    """Deterministic drives (B, 4) V for observations (B, 200) V; a wrong size raises ``BadInput``."""
    o = torch.as_tensor(np.asarray(obs, dtype=np.float32))
    if o.ndim == 1:
        o = o[None]
    if o.ndim != 2 or o.shape[1] != OBS_DIM:
        raise BadInput(f"observation must have {OBS_DIM} values per row (50 samples x 4 sensors), got shape {tuple(o.shape)}")
    with torch.no_grad():
        return actor(o).numpy()
