"""REINFORCE (Williams 1992): the score-function policy gradient of a Gaussian exploration policy, with
truncated returns and the common-random-numbers baseline, on the paper's observation, action and reward.

No critic network and no replay. The policy is N(mu(s), ``explore_white_v``^2 I) around the shipped
deterministic actor mu (``ActorMLP``, near-linear: ``actor_obs_scale`` 1, biases 0). The ``num_envs``
rows share ``exciter_groups`` exciter realisations. The loop steps ``window_steps`` samples per row.
Then every sample t whose return has completed gives

    G_t = sum_{k < horizon} r_{t+k}   (reward -sum y^2, undiscounted, truncated at ``horizon``),
    A_t = G_t - (mean G_t of the other rows of its exciter group)   (leave-one-out: a baseline),

and the actor takes one Adam step on the REINFORCE loss -mean_t log pi(a_t | s_t) A_t. For this
fixed-std Gaussian, its gradient is -mean_t (d mu(s_t) / d theta)^T eps_t A_t / sigma^2, with
eps_t = a_t - mu(s_t) the drive noise. So the loss is written in that form, -mean_t mu(s_t) . g_t with
g_t = eps_t A_t / sigma^2 held fixed. It is also the actor loss of a deterministic policy gradient
whose compatible critic is fitted by Monte Carlo (Silver et al. 2014, section 4.3). TorchRL's
``ReinforceLoss`` is not used: it requires a critic network and fits it, where the baseline here is
the other rows' returns; the environment, the shipped actor, the periodic evaluation, the shield and
the checkpoints are the other agents' (``rl_common``).

The samples are ``horizon`` samples old when used, i.e. the actor of ``horizon / window_steps`` updates
before. The returns cross no episode boundary: when the rows reset, the samples still waiting are
dropped.

``gradient``:
- "small-signal" (the default) back-propagates the (4, 200) matrix mean_t g_t obs_t^T through the
  actor's obs = 0 Jacobian. For u = J obs, -mean mu(obs_t) . g_t = -<J, mean g_t obs_t^T>. That is the
  exact gradient for a linear actor, and for the near-linear one the gradient of its linearisation
  (measured: cosine 0.993-1.000 with the network gradient at sensor levels of 0.05-0.3 V). It costs
  one Jacobian instead of a backward pass over the window's samples, 5x less per update.
- "network" back-propagates through the network at every sample.

The stability shield (``loop_radius_max``, on the training plant's FIR model at obs = 0, or on
``loop_model``, checked every ``loop_check_every`` updates by counting the loop's poles outside the
bound, ``rl_common.LoopPoleCount``) goes back to the last accepted actor and clears Adam's moments; the
learning rate is kept. For the last ``lr_end_fraction`` of ``total_steps`` the learning rate is
``lr_end``.

Defaults: ``experiments/rl15/mc_dpg_path.py``'s measured recipe (session 16), 64 rows in one exciter
group, windows of 100 samples, returns of 300, Adam 3e-5, then 1e-5 for the last fifth, drive noise
0.1 V, bound 0.9998. See agents/policies/README.md, "REINFORCE as an agent".

Run: ``avcbench train reinforce --plant fir --seed 1 --out runs/reinforce-fir-s1.ckpt``.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents import rl_common as C
from plants.errors import BadInput

AGENT = "reinforce"
GRADIENTS = ("small-signal", "network")


@dataclass
class ReinforceConfig(C.CommonConfig):
    """REINFORCE settings (defaults: session 16's measured recipe; see the module docstring)."""

    gamma: float = 1.0
    """The returns are undiscounted (1; other values are refused): ``horizon`` truncates them instead."""
    exciter_groups: int = 1
    """Exciter realisations shared by the rows (the baseline is the other rows of a row's group)."""
    actor_obs_scale: float = 1.0
    """The actor's own observation scale (1: near-linear; see ``CommonConfig``)."""
    loop_radius_max: float = 0.9998
    """Stability shield bound (0 = off)."""
    loop_check_every: int = 4
    """Updates between two shield checks (each ~0.01 s on ``fir``, ~0.04 s on ``fir-broadband``)."""
    episode_steps: int = 100_000
    """Steps per episode (the paper's 1e5)."""
    total_steps: int = 64_000_000
    """Plant-steps over all rows (10,000 updates at the defaults)."""
    window_steps: int = 100
    """Loop samples per row between two updates."""
    horizon: int = 300
    """Samples in each truncated return (0.3 s at 1 kHz)."""
    explore_white_v: float = 0.1
    """Standard deviation (V) of the policy's white Gaussian drive noise, per drive."""
    lr: float = 3e-5
    """Adam learning rate."""
    lr_end: float = 1e-5
    """Adam learning rate for the last ``lr_end_fraction`` of ``total_steps``."""
    lr_end_fraction: float = 0.2
    """Fraction of ``total_steps`` at ``lr_end`` (0: ``lr`` throughout)."""
    gradient: str = "small-signal"
    """"small-signal" (through the actor's obs = 0 Jacobian) or "network" (through every sample)."""
    eval_every_steps: int = 2_560_000
    """Evaluate on sim1 every this many plant-steps (400 updates at the defaults; 0: never)."""
    curve_every_steps: int = 640_000
    """Learning-curve row every this many plant-steps."""


def check_config(cfg: ReinforceConfig) -> None:
    """Refuse settings the loop cannot run (``BadInput``, one line each): the common checks, then
    REINFORCE's own."""
    C.check_config(cfg)
    if cfg.gradient not in GRADIENTS:
        raise BadInput(f"gradient must be one of {', '.join(map(repr, GRADIENTS))}, got {cfg.gradient!r}")
    if cfg.window_steps < 1 or cfg.horizon < 1:
        raise BadInput(f"window_steps and horizon must be >= 1, got {cfg.window_steps} and {cfg.horizon}")
    if cfg.horizon + cfg.window_steps > cfg.episode_steps:
        raise BadInput(f"horizon + window_steps ({cfg.horizon + cfg.window_steps}) must fit in an episode "
                       f"of episode_steps={cfg.episode_steps}")
    if not cfg.explore_white_v > 0:
        raise BadInput(f"explore_white_v must be > 0 (the policy's noise), got {cfg.explore_white_v}")
    # settings of the other agents that this loop does not implement: refused, never silently ignored
    unused = {"gamma": (cfg.gamma, 1.0), "bc_teacher": (cfg.bc_teacher, ""),
              "effort_weight": (cfg.effort_weight, 0.0), "loop_linearise_at": (cfg.loop_linearise_at, "zero")}
    for name, (value, only) in unused.items():
        if value != only:
            raise BadInput(f"reinforce does not use {name} (only {only!r}), got {value!r}")
    C.require_groups(cfg, "the leave-one-out baseline")


def action_gradients(eps: torch.Tensor, returns: torch.Tensor, groups: int, sigma_v: float) -> torch.Tensor:
    """Per-sample action gradients g_t = eps_t A_t / sigma^2 (T, B, 4): eps (T, B, 4) V the drive
    noise, returns (T, B) the truncated returns, A_t the return less the mean return of the other rows
    of the exciter group (``rl_common.leave_one_out``). E[g_t] is d E[G_t] / d mu(s_t), the
    score-function identity for N(mu, sigma^2 I)."""
    adv = C.leave_one_out(returns.T, groups).T.float()
    return eps * adv.unsqueeze(-1) / sigma_v ** 2


def actor_loss(actor, obs: torch.Tensor, g: torch.Tensor, gradient: str) -> torch.Tensor:
    """-mean_t mu(obs_t) . g_t, obs (N, 200) V, g (N, 4) the fixed per-sample action gradients
    (eps_t A_t / sigma^2); "small-signal": with mu replaced by its obs = 0 Jacobian (see the docstring)."""
    if gradient == "network":
        return -(actor(obs) * g).sum(-1).mean()
    jac = torch.autograd.functional.jacobian(actor, torch.zeros(obs.shape[1]), create_graph=True, vectorize=True)
    return -(jac * (g.T @ obs / obs.shape[0])).sum()


class Window:
    """The samples whose returns are not complete yet: a ring of ``horizon + window_steps`` samples
    of (obs, eps) per row, and the running sums of each row's rewards (float64)."""

    def __init__(self, cfg: ReinforceConfig):
        self.k, self.keep = cfg.horizon, cfg.horizon + cfg.window_steps
        self.obs = torch.zeros(self.keep, cfg.num_envs, C.OBS_DIM)
        self.eps = torch.zeros(self.keep, cfg.num_envs, C.N_ACT)
        self.cum = torch.zeros(self.keep + 1, cfg.num_envs, dtype=torch.float64)
        self.n = 0          # samples pushed since the episode began
        self.used = 0       # samples already handed out

    def clear(self) -> None:
        self.n = self.used = 0

    def push(self, obs, eps, reward) -> None:
        """Sample n: the observation it acted on, its drive noise, and the reward r_n (B,) it earned."""
        i = self.n % self.keep
        self.obs[i], self.eps[i] = obs, eps
        self.cum[(self.n + 1) % (self.keep + 1)] = self.cum[self.n % (self.keep + 1)] + reward.double()
        self.n += 1

    def complete(self):
        """(obs (T, B, 200), eps (T, B, 4), G (T, B) returns) of the samples completed since the last call."""
        ts = np.arange(self.used, self.n - self.k)
        self.used = max(self.used, self.n - self.k)
        if ts.size == 0:
            return None
        c = self.keep + 1
        g_ret = self.cum[torch.from_numpy((ts + self.k) % c)] - self.cum[torch.from_numpy(ts % c)]
        idx = torch.from_numpy(ts % self.keep)
        return self.obs[idx], self.eps[idx], g_ret


def train(cfg: ReinforceConfig, out, resume: bool = False, progress: bool = True, log=None, rerun=None) -> dict:
    """Train ``cfg`` into checkpoint ``out`` (and its actor file and curve beside it); ``rerun``: a .rrd
    path for the curve. Returns the training summary (as the other agents' ``train``)."""
    out = Path(out)
    log = log or (lambda m: print(m, file=sys.stderr))
    check_config(cfg)
    C.seed_everything(cfg.seed, cfg.threads)
    actor = C.make_actor(cfg)
    params = C.select_trainable(actor.named_parameters(), cfg)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    modules = {"actor": actor, "opt": opt}
    steps, updates, wall_before, scale = 0, 0, 0.0, None
    curve, evals = C.Curve(), []
    best = {"score": -math.inf, "state": None, "eval": None, "steps": 0}
    time_to_threshold = None
    if resume:
        ck = C.load_checkpoint(out, AGENT)
        for k, m in modules.items():
            m.load_state_dict(ck["state"][k])
        ex = ck["extra"]
        steps, updates, wall_before, scale = ex["steps"], ex["updates"], ex["wall_s"], ex["reward_scale"]
        curve, best, evals = C.Curve(ex["curve"]), ex["best"], ex["evals"]
        time_to_threshold = ex.get("time_to_threshold")
        torch.set_rng_state(ex["torch_rng"])
    if scale is None:
        scale = C.resolve_reward_scale(cfg)
    env = C.make_train_env(cfg)
    if resume:
        env.set_seed(cfg.seed + steps)   # the loop restarts from rest; the waiting samples were not saved
    col = C.Collect(env)
    col.start()
    rr = C.RerunCurve(AGENT, rerun) if rerun else None
    win = Window(cfg)
    sigma, b = cfg.explore_white_v, cfg.num_envs
    bar = C.Progress(cfg.total_steps, steps, disable=not progress, desc=AGENT)
    t0 = time.perf_counter()
    last_ckpt = t0
    next_eval = C.next_multiple(steps, cfg.eval_every_steps)
    next_curve = C.next_multiple(steps, cfg.curve_every_steps)
    wall = lambda: wall_before + time.perf_counter() - t0  # noqa: E731
    lr_end_at = cfg.total_steps * (1.0 - cfg.lr_end_fraction)
    shield = C.StabilityShield(actor, None, cfg, log) if cfg.loop_radius_max else None
    rewards, loss_v = [], float("nan")

    def finish() -> dict:
        extra = {"steps": steps, "updates": updates, "wall_s": wall(), "reward_scale": scale, "curve": curve.rows,
                 "best": best, "evals": evals, "torch_rng": torch.get_rng_state(), "time_to_threshold": time_to_threshold}
        return C.write_run(out, AGENT, cfg, modules, extra, actor, best, curve, wall(), steps, time_to_threshold)

    try:
        while steps < cfg.total_steps and not (cfg.max_wall_s and wall() >= cfg.max_wall_s):
            # --- the loop: window_steps samples per row with the Gaussian policy ---
            with torch.no_grad():
                for _ in range(cfg.window_steps):
                    obs = col.td.get("observation").clone()
                    eps = sigma * torch.randn(b, C.N_ACT)
                    tr = col.step((actor(obs) + eps).clamp(-2.0, 2.0))
                    r = tr.get(("next", "reward")).squeeze(-1) * scale
                    win.push(obs, eps, r)
                    rewards.append(float(r.mean()))
                    if bool(tr.get(("next", "done")).any()):
                        if not bool(tr.get(("next", "done")).all()):
                            raise RuntimeError("reinforce expects every row to end its episode at the same step")
                        win.clear()      # no return crosses a reset
            steps += b * cfg.window_steps
            # --- the algorithm: returns, leave-one-out advantages, one Adam step ---
            done = win.complete()
            if done is not None:
                obs_t, eps_t, g_ret = done
                g = action_gradients(eps_t, g_ret, cfg.exciter_groups, sigma)
                for group in opt.param_groups:
                    group["lr"] = cfg.lr_end if (cfg.lr_end_fraction and steps > lr_end_at) else cfg.lr
                loss = actor_loss(actor, obs_t.reshape(-1, C.OBS_DIM), g.reshape(-1, C.N_ACT), cfg.gradient)
                opt.zero_grad()
                loss.backward()
                opt.step()
                loss_v = float(loss.detach())
                updates += 1
                if shield is not None:
                    before = shield.rollbacks
                    shield.check(updates)
                    if shield.rollbacks > before:
                        opt.state.clear()          # Adam's moments carried the rejected step
            ret = col.pop_returns()
            bar.update(b * cfg.window_steps, steps, updates, ret)
            if ret is not None:
                curve.add(plant_steps=steps, wall_s=round(wall(), 2), episode_return=ret)
            if steps >= next_curve:
                next_curve = C.next_multiple(steps, cfg.curve_every_steps)
                curve.add(plant_steps=steps, wall_s=round(wall(), 2), mean_reward_scaled=float(np.mean(rewards)),
                          loss_actor=loss_v)
                rewards = []
                if rr is not None:
                    rr.log("train/mean_reward_scaled", steps, curve.rows[-1]["mean_reward_scaled"])
            if steps >= next_eval:
                next_eval = C.next_multiple(steps, cfg.eval_every_steps)
                best, time_to_threshold = C.periodic_eval(AGENT, actor, cfg, steps, wall(), evals, curve, best,
                                                          time_to_threshold, lambda m: bar.bar.write(m, file=sys.stderr), rr,
                                                          shield=shield)
            if time.perf_counter() - last_ckpt >= cfg.checkpoint_every_s:
                finish()
                last_ckpt = time.perf_counter()
    finally:
        bar.close()
        if rr is not None:
            rr.close()
    prov = finish()
    if shield is not None:
        shield.report()
    return C.run_summary(AGENT, out, steps, updates, wall(), scale, time_to_threshold, best, evals, prov, shield,
                         curve.rows)
