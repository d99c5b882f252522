"""TD3 (Fujimoto et al. 2018) on TorchRL building blocks, with the paper's observation, action, reward.

Differences from DDPG (``agents/ddpg.py``): two critics and the smaller of their targets
(``TD3Loss``, ``num_qvalue_nets=2``), target-policy smoothing, and actor/target updates every
``policy_delay`` critic steps. TorchRL's reference (sota-implementations/td3: policy_noise 0.2,
noise_clip 0.5 in action units of +-1) is adapted to volts: the smoothing noise is 0.05 V clipped at
0.1 V, because a single-sample 0.2 V step on an actuator already moves the sensors by ~0.2 V through
the FIR model's direct taps. Exploration: band-limited noise as DDPG (``rl_common.BandNoise``).

Run: ``avcbench train td3 --plant fir --seed 0 --out runs/td3-fir-s0.ckpt``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule

from agents import rl_common as C

AGENT = "td3"


@dataclass
class TD3Config(C.OffPolicyConfig):
    """TD3 settings (defaults: the shipped td3 policy)."""

    policy_noise_v: float = 0.05
    """Target-policy smoothing noise (V, white, on the target action only)."""
    noise_clip_v: float = 0.1
    """Clip of the smoothing noise (V)."""
    policy_delay: int = 2
    """Critic steps per actor (and target) step."""
    lr_actor: float = 1e-5
    """Actor learning rate (Adam)."""
    grad_clip: float = 10.0
    """Gradient-norm clip of actor and critics."""


class _ObsOnly(torch.nn.Module):
    """The actor, called with (observation, past drives), acting on the observation alone."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def forward(self, observation, past_actions):
        return self.actor(observation)


def make_agent(cfg: TD3Config, init_state: dict | None = None) -> dict:
    from torchrl.data import Bounded
    from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

    actor = C.make_actor(cfg, init_state)
    critic = C.make_critic(cfg)
    if cfg.critic_past_actions:
        # TD3Loss builds the critic's input from the actor's in_keys and outputs: let the actor module
        # carry the past drives through (it ignores them)
        actor_m = TensorDictModule(_ObsOnly(actor), in_keys=["observation", "past_actions"], out_keys=["action"])
    else:
        actor_m = TensorDictModule(actor, in_keys=["observation"], out_keys=["action"])
    critic_m = TensorDictModule(critic, in_keys=C.critic_in_keys(cfg), out_keys=["state_action_value"])
    spec = Bounded(low=-2.0, high=2.0, shape=(4,))
    loss = TD3Loss(actor_m, critic_m, action_spec=spec, num_qvalue_nets=2, policy_noise=cfg.policy_noise_v,
                   noise_clip=cfg.noise_clip_v, loss_function=cfg.loss_function, delay_actor=True, delay_qvalue=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    updater = SoftUpdate(loss, tau=cfg.tau)
    opt_actor = torch.optim.Adam(C.actor_trainables(loss.actor_network_params, cfg), lr=cfg.lr_actor)
    opt_critic = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=cfg.lr_critic)
    return {"actor": actor, "loss": loss, "updater": updater, "opt_actor": opt_actor, "opt_critic": opt_critic}


check_config = C.check_config
"""Refuse bad settings before anything runs (``BadInput``): TD3 has no checks beyond the common ones."""


def train(cfg: TD3Config, out, resume: bool = False, progress: bool = True, log=None, rerun=None) -> dict:
    check_config(cfg)
    C.seed_everything(cfg.seed, cfg.threads)
    init_state, prov_extra, pre_wall_s = C.warm_start(cfg, resume, log)
    a = make_agent(cfg, init_state)
    noise = C.BandNoise(cfg.num_envs, cfg.explore_sigma_init_v, cfg.explore_sigma_end_v,
                        cfg.explore_anneal_steps // cfg.num_envs, cfg.explore_band_hz, seed=cfg.seed,
                        white_v=cfg.explore_white_v)
    actor, loss = a["actor"], a["loss"]
    n_upd = [0]
    last_actor_loss = [0.0]

    def behaviour(obs):
        return (actor(obs) + noise.next()).clamp(-2.0, 2.0)

    def update(batch) -> dict:
        # --- the algorithm: twin critics every step; actor and targets every policy_delay steps ---
        n_upd[0] += 1
        td = loss(batch)
        a["opt_critic"].zero_grad()
        td["loss_qvalue"].backward(retain_graph=False)
        torch.nn.utils.clip_grad_norm_(loss.qvalue_network_params.flatten_keys().values(), cfg.grad_clip)
        a["opt_critic"].step()
        if n_upd[0] % cfg.policy_delay == 0 and n_upd[0] > cfg.critic_warmup_updates:
            td_a = loss.actor_loss(batch)[0] if hasattr(loss, "actor_loss") else loss(batch)["loss_actor"]
            a["opt_actor"].zero_grad()
            td_a.backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.grad_clip)
            a["opt_actor"].step()
            a["updater"].step()
            last_actor_loss[0] = float(td_a.detach())
        return {"actor": last_actor_loss[0], "critic": float(td["loss_qvalue"].detach())}

    parts = {"pre_wall_s": pre_wall_s, "provenance": prov_extra, "update_count": n_upd, "actor": actor, "behaviour": behaviour, "noise": noise,
             "modules": {"loss": loss, "opt_actor": a["opt_actor"], "opt_critic": a["opt_critic"]}}
    return C.run_off_policy(AGENT, cfg, parts, update, out, resume=resume, progress=progress, log=log, rerun=rerun)
