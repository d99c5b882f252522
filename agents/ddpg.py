"""DDPG, the paper's agent (Lillicrap et al. 2016), on TorchRL building blocks.

Paper's set-up (``../shared/notes/paper.md``): state = last 50 samples of the 4 sensors, action = 4
drives in +-2 V, reward = -(sum of squared sensors), actor and critic with three hidden layers of 200
tanh units, FIFO replay, exciter = 50-60 Hz narrow-band noise. Pieces: ``DDPGLoss`` (TD(0) target with
``gamma``), ``SoftUpdate`` target networks, ``TensorDictReplayBuffer`` + ``LazyTensorStorage`` (FIFO,
uniform sampling), band-limited Gaussian exploration (``rl_common.BandNoise``; why not TorchRL's white
``AdditiveGaussianModule``: see ``rl_common``). The loop (``rl_common.run_off_policy``) steps
``num_envs`` plants per env step.

Run: ``avcbench train ddpg --plant fir --seed 0 --out runs/ddpg-fir-s0.ckpt``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule

from agents import rl_common as C

AGENT = "ddpg"


@dataclass
class DDPGConfig(C.OffPolicyConfig):
    """DDPG settings (defaults: the shipped ddpg policy)."""

    grad_clip: float = 10.0
    """Gradient-norm clip of actor and critic."""
    actor_every: int = 1
    """The actor steps at every this many critic steps (1 = the paper's DDPG; TD3's ``policy_delay``
    without its other parts). With ``updates_per_step`` k and ``actor_every`` k the actor moves as often
    per plant-step as at 1 and 1, and the critic fits each actor with k times the gradient steps."""


# -- builders -----------------------------------------------------------------------------------
def make_agent(cfg: DDPGConfig, init_state: dict | None = None) -> dict:
    """Actor (ActorMLP), critic, DDPGLoss with its TD(0) estimator, SoftUpdate and optimizers."""
    from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

    actor = C.make_actor(cfg, init_state)
    critic = C.make_critic(cfg)
    actor_m = TensorDictModule(actor, in_keys=["observation"], out_keys=["action"])
    critic_m = TensorDictModule(critic, in_keys=C.critic_in_keys(cfg), out_keys=["state_action_value"])
    loss = DDPGLoss(actor_m, critic_m, delay_actor=True, delay_value=True, loss_function=cfg.loss_function)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    updater = SoftUpdate(loss, tau=cfg.tau)
    opt_actor = torch.optim.Adam(C.actor_trainables(loss.actor_network_params, cfg), lr=cfg.lr_actor)
    opt_critic = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=cfg.lr_critic)
    return {"actor": actor, "critic": critic, "loss": loss, "updater": updater,
            "opt_actor": opt_actor, "opt_critic": opt_critic}


check_config = C.check_config
"""Refuse bad settings before anything runs (``BadInput``): DDPG has no checks beyond the common ones."""


def train(cfg: DDPGConfig, out, resume: bool = False, progress: bool = True, log=None, rerun=None) -> dict:
    check_config(cfg)
    C.seed_everything(cfg.seed, cfg.threads)
    init_state, prov_extra, pre_wall_s = C.warm_start(cfg, resume, log)
    a = make_agent(cfg, init_state)
    noise = C.BandNoise(cfg.num_envs, cfg.explore_sigma_init_v, cfg.explore_sigma_end_v,
                        cfg.explore_anneal_steps // cfg.num_envs, cfg.explore_band_hz, seed=cfg.seed,
                        white_v=cfg.explore_white_v)
    actor, loss = a["actor"], a["loss"]

    def behaviour(obs):
        return (actor(obs) + noise.next()).clamp(-2.0, 2.0)

    n_upd = [0]

    def update(batch) -> dict:
        # --- the algorithm: critic to the TD(0) target, actor up the critic's gradient, targets soft ---
        n_upd[0] += 1
        actor_steps = n_upd[0] > cfg.critic_warmup_updates and n_upd[0] % cfg.actor_every == 0
        td = loss(batch)
        a["opt_critic"].zero_grad()
        a["opt_actor"].zero_grad()
        # the actor's loss reads the critic through detached parameters, so it never moves the critic:
        # back-propagate it only at the updates where the actor steps
        (td["loss_value"] + td["loss_actor"] if actor_steps else td["loss_value"]).backward()
        torch.nn.utils.clip_grad_norm_(a["critic"].parameters(), cfg.grad_clip)
        a["opt_critic"].step()
        if actor_steps:
            torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.grad_clip)
            a["opt_actor"].step()
        a["updater"].step()
        return {"actor": float(td["loss_actor"].detach()), "critic": float(td["loss_value"].detach())}

    parts = {"pre_wall_s": pre_wall_s, "provenance": prov_extra, "update_count": n_upd, "actor": actor, "behaviour": behaviour, "noise": noise,
             "modules": {"loss": loss, "opt_actor": a["opt_actor"], "opt_critic": a["opt_critic"]}}
    return C.run_off_policy(AGENT, cfg, parts, update, out, resume=resume, progress=progress, log=log, rerun=rerun)
