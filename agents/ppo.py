"""PPO (Schulman et al. 2017, clipped objective) with GAE, on TorchRL building blocks, with the
paper's observation, action and reward.

Policy: the SAC policy form (``agents.sac.make_policy``): a TanhNormal on +-2 V around an
``ActorMLP`` body with a learned state-independent std; what ships is its deterministic mean, which
is exactly ``ActorMLP``. Critic: ``ValueMLP`` (3 x 200 tanh). ``ClipPPOLoss`` + ``GAE``.
TorchRL's reference (sota-implementations/ppo, MuJoCo: 1 M frames, 64-step rollouts, 10 epochs,
clip 0.2, lr 3e-4, gamma 0.99, lambda 0.95) is adapted: gamma as the other agents, std starting at
``init_std`` (white policy noise is amplified out of band by the FIR model, see ``rl_common``),
no entropy bonus, rollouts of ``rollout_steps`` per row over ``num_envs`` rows. Options beyond the
reference: common random numbers (``exciter_groups`` + ``cross_row_baseline``: rows that share an
exciter realisation, each row's advantage taken against the others'), the stability shield
(``loop_radius_max``) and ``loop_restore_radius`` (see ``agents/policies/README.md`` for what each did).

Run: ``avcbench train ppo --plant fir --seed 0 --out runs/ppo-fir-s0.ckpt``.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from agents import rl_common as C

AGENT = "ppo"


@dataclass
class PPOConfig(C.CommonConfig):
    """PPO settings (defaults: the shipped ppo policy)."""

    rollout_steps: int = 64
    """Steps per row per rollout (the rollout holds num_envs x rollout_steps transitions)."""
    epochs: int = 4
    """Passes over each rollout."""
    minibatch: int = 1024
    """Transitions per gradient step."""
    lr: float = 3e-4
    """Adam learning rate (critic, and the actor unless ``lr_actor``)."""
    lr_actor: float = 0.0
    """Adam learning rate of the actor (0: ``lr``); small for fine-tuning a warm-started actor."""
    clip_epsilon: float = 0.2
    """PPO ratio clip."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    init_std: float = 0.01
    """Initial pre-tanh standard deviation of the policy."""
    critic_coeff: float = 1.0
    """Weight of the critic loss."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    anneal_lr: bool = False
    """Anneal every learning rate linearly to 0 over ``total_steps``, per rollout (CleanRL's and
    TorchRL's sota PPO do; off by default, as the shipped ppo policy was trained)."""
    loop_restore_radius: float = 0.0
    """0 = off. After each rollout's updates, if the actor's small-signal loop on the training plant's
    FIR model has a pole beyond this radius, gradient steps on the poles' excess move the actor back
    inside (``rl_common.LoopRestore``)."""
    cross_row_baseline: bool = False
    """Subtract from each row's GAE advantage the mean advantage, at the same step, of the other rows
    of its exciter group (needs ``exciter_groups`` with >= 2 rows per group). The rows of a group see
    the same exciter, so this removes the part of the return the exciter decides and no action of
    the row can change: a baseline (it depends on other rows only), so the gradient stays unbiased."""


def cross_row_advantage(adv: torch.Tensor, groups: int) -> torch.Tensor:
    """Leave-one-out baseline over exciter groups: ``adv`` (B, T, 1) -> adv[i] minus the mean of
    adv[j] over the other rows j of i's group at the same step (``rl_common.leave_one_out``)."""
    return C.leave_one_out(adv, groups)


def make_agent(cfg: PPOConfig, init_state: dict | None = None) -> dict:
    from torchrl.data import Bounded
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from agents.sac import make_policy

    spec = Bounded(low=-2.0, high=2.0, shape=(4,))
    policy, mean, head = make_policy(cfg, spec, return_log_prob=True, init_state=init_state)
    value = TensorDictModule(C.ValueMLP(cfg.hidden, cfg.obs_scale), in_keys=["observation"], out_keys=["state_value"])
    adv = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=value, average_gae=False)
    loss = ClipPPOLoss(policy, value, clip_epsilon=cfg.clip_epsilon, entropy_bonus=False,
                       critic_coeff=cfg.critic_coeff, loss_critic_type="l2", normalize_advantage=True)
    # the actor's biases stay 0 unless cfg.actor_bias (as for the other agents: see CommonConfig.actor_bias)
    named = list(loss.named_parameters())
    actor_p = C.select_trainable([(n, p) for n, p in named if "mean.net" in n], cfg)
    other_p = [p for n, p in named if "mean.net" not in n]       # the critic and the policy's log-std
    opt = torch.optim.Adam([{"params": other_p}, {"params": actor_p, "lr": cfg.lr_actor or cfg.lr}], lr=cfg.lr)
    return {"actor": mean, "policy": policy, "value": value, "adv": adv, "loss": loss, "opt": opt}


check_config = C.check_config
"""Refuse bad settings before anything runs (``BadInput``): PPO has no checks beyond the common ones."""


def train(cfg: PPOConfig, out, resume: bool = False, progress: bool = True, log=None, rerun=None) -> dict:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    check_config(cfg)
    out = Path(out)
    log = log or (lambda m: print(m, file=sys.stderr))
    C.seed_everything(cfg.seed, cfg.threads)
    init_state, prov_extra, pre_wall_s = C.warm_start(cfg, resume, log)
    if cfg.cross_row_baseline:
        C.require_groups(cfg, "cross_row_baseline")
    a = make_agent(cfg, init_state)
    policy, loss, opt = a["policy"], a["loss"], a["opt"]
    modules = {"loss": loss, "opt": opt}
    steps, updates, wall_before, scale = 0, 0, pre_wall_s, None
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
        prov_extra = ex.get("provenance", {})
        torch.set_rng_state(ex["torch_rng"])
    if scale is None:
        scale = C.resolve_reward_scale(cfg)
    env = C.make_train_env(cfg)
    if resume:
        env.set_seed(cfg.seed + steps)
    col = C.Collect(env)
    col.start()
    rr = C.RerunCurve(AGENT, rerun) if rerun else None
    b, t_roll = cfg.num_envs, cfg.rollout_steps
    bar = C.Progress(cfg.total_steps, steps, disable=not progress, desc=AGENT)
    t0 = time.perf_counter()
    last_ckpt = t0
    next_eval = C.next_multiple(steps, cfg.eval_every_steps)
    wall = lambda: wall_before + time.perf_counter() - t0  # noqa: E731

    def finish() -> dict:
        extra = {"steps": steps, "updates": updates, "wall_s": wall(), "reward_scale": scale, "curve": curve.rows,
                 "best": best, "evals": evals, "torch_rng": torch.get_rng_state(), "time_to_threshold": time_to_threshold,
                 "provenance": prov_extra}
        return C.write_run(out, AGENT, cfg, modules, extra, a["actor"], best, curve, wall(), steps, time_to_threshold,
                           **prov_extra)

    # the stability shield acts on the mean network; PPO's one optimizer also moves the critic, so a
    # rollback leaves the learning rates alone
    shield = C.StabilityShield(a["actor"], None, cfg, log) if cfg.loop_radius_max else None
    restore = C.LoopRestore(cfg.plant, cfg.loop_restore_radius) if cfg.loop_restore_radius else None
    shield_rng = torch.Generator().manual_seed(cfg.seed)   # its own stream: the run's RNG is not touched
    try:
        while steps < cfg.total_steps and not (cfg.max_wall_s and wall() >= cfg.max_wall_s):
            # --- collect a rollout with the stochastic policy ---
            rollout = []
            # RANDOM: TorchRL's ProbabilisticActor acts by its mode unless told to sample; a rollout of
            # the mode has no exploration, constant log-probabilities and a zero policy gradient
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                for _ in range(t_roll):
                    td = policy(col.td.select("observation").clone())
                    tr = col.step(td.get("action"))
                    for k in td.keys():
                        if k not in ("observation", "action"):
                            tr.set(k, td.get(k))
                    rollout.append(tr.exclude("step_count", ("next", "step_count")))
            data = torch.stack(rollout, dim=1)  # (B, T): time last, as GAE expects
            r_v2 = data.get(("next", "reward"))
            if cfg.effort_weight:
                r_v2 = r_v2 - cfg.effort_weight * data.get("action").pow(2).sum(-1, keepdim=True)
            data.set(("next", "reward"), r_v2 * scale)
            if cfg.anneal_lr:   # the fraction left before this rollout's steps, as CleanRL's PPO
                left = max(0.0, 1.0 - steps / cfg.total_steps)
                for group, base in zip(opt.param_groups, (cfg.lr, cfg.lr_actor or cfg.lr)):
                    group["lr"] = base * left
            steps += b * t_roll
            # --- the algorithm: GAE advantages, then clipped-ratio epochs over minibatches ---
            with torch.no_grad():
                a["adv"](data)
                if cfg.cross_row_baseline:
                    data.set("advantage", cross_row_advantage(data.get("advantage"), cfg.exciter_groups))
            flat = data.reshape(-1)
            if shield is not None and cfg.loop_linearise_at in ("visited", "zero+visited"):
                pick = torch.randperm(flat.shape[0], generator=shield_rng)[:256]
                shield.obs = flat.get("observation")[pick]
            for _ in range(cfg.epochs):
                perm = torch.randperm(flat.shape[0])
                for i in range(0, flat.shape[0], cfg.minibatch):
                    mb = flat[perm[i:i + cfg.minibatch]]
                    ltd = loss(mb)
                    total = ltd["loss_objective"] + ltd["loss_critic"]
                    opt.zero_grad()
                    total.backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), cfg.grad_clip)
                    opt.step()
                    updates += 1
                    if shield is not None:
                        shield.check(updates)
            if restore is not None:
                restore.restore(a["actor"])
            ret = col.pop_returns()
            bar.update(b * t_roll, steps, updates, ret)
            curve.add(plant_steps=steps, wall_s=round(wall(), 2), episode_return=("" if ret is None else ret),
                      mean_reward_scaled=float(data.get(("next", "reward")).mean()),
                      loss_actor=float(ltd["loss_objective"].detach()), loss_critic=float(ltd["loss_critic"].detach()))
            if rr is not None:
                rr.log("train/mean_reward_scaled", steps, curve.rows[-1]["mean_reward_scaled"])
            if steps >= next_eval:
                next_eval = C.next_multiple(steps, cfg.eval_every_steps)
                best, time_to_threshold = C.periodic_eval(AGENT, a["actor"], cfg, steps, wall(), evals, curve, best,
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
