"""SAC (Haarnoja et al. 2018) on TorchRL building blocks, with the paper's observation, action, reward.

Policy: a tanh-squashed Gaussian (``TanhNormal`` on +-2 V) whose mean network is exactly the shipped
``agents.mlp.ActorMLP`` body (3 x 200 tanh; the loc is its last linear layer, so the deterministic
action 2 tanh(loc) *is* ``ActorMLP``), with a learned state-independent log standard deviation.
Twin critics (``SACLoss``, ``num_qvalue_nets=2``), learned temperature.

Adapted from TorchRL's reference (sota-implementations/sac: target_entropy "auto" = -4, alpha_init 1)
because of the plant: the policy's own samples are white noise, and the FIR model amplifies white
drive noise by 2-20 V/V outside 50-60 Hz (see ``rl_common``). The std therefore starts at
``init_std`` (pre-tanh; 0.01 -> ~0.02 V) and the entropy target is low (``target_entropy``),
alpha starts at 1e-3 (rewards are scaled to ~-1 per step).

Run: ``avcbench train sac --plant fir --seed 0 --out runs/sac-fir-s0.ckpt``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from agents import rl_common as C
from agents.mlp import ActorMLP

AGENT = "sac"


@dataclass
class SACConfig(C.OffPolicyConfig):
    """SAC settings (defaults: the shipped sac policy)."""

    lr_actor: float = 1e-5
    """Actor learning rate (Adam)."""
    lr_alpha: float = 3e-4
    """Temperature learning rate (Adam)."""
    alpha_init: float = 1e-3
    """Initial entropy temperature."""
    target_entropy: float = -16.0
    """Entropy target (nats, 4 actions): about a 0.005 pre-tanh std per drive."""
    init_std: float = 0.01
    """Initial pre-tanh standard deviation of the policy."""
    grad_clip: float = 10.0
    """Gradient-norm clip."""


class GaussianHead(nn.Module):
    """obs (..., 200) -> (loc (..., 4), scale (..., 4)): loc from an ActorMLP body, scale = exp(log_std)."""

    def __init__(self, mean: ActorMLP, init_std: float):
        super().__init__()
        self.mean = mean
        self.log_std = nn.Parameter(torch.full((4,), math.log(init_std)))

    def forward(self, observation):
        loc = self.mean.net(observation * self.mean.obs_scale)
        scale = self.log_std.clamp(-12, 1).exp().expand_as(loc)
        return loc, scale


def make_policy(cfg, spec, return_log_prob: bool = False, init_state: dict | None = None):
    """The ProbabilisticActor (TanhNormal on +-2 V) around an ActorMLP body; returns (policy, ActorMLP)."""
    from torchrl.modules import ProbabilisticActor, TanhNormal

    mean = C.make_actor(cfg, init_state)
    head = GaussianHead(mean, cfg.init_std)
    policy = ProbabilisticActor(TensorDictModule(head, in_keys=["observation"], out_keys=["loc", "scale"]),
                                in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
                                distribution_kwargs={"low": -2.0, "high": 2.0}, return_log_prob=return_log_prob)
    return policy, mean, head


def make_agent(cfg: SACConfig, init_state: dict | None = None) -> dict:
    from torchrl.data import Bounded
    from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

    spec = Bounded(low=-2.0, high=2.0, shape=(4,))
    policy, mean, head = make_policy(cfg, spec, init_state=init_state)
    critic = C.make_critic(cfg)
    critic_m = TensorDictModule(critic, in_keys=C.critic_in_keys(cfg), out_keys=["state_action_value"])
    loss = SACLoss(policy, critic_m, num_qvalue_nets=2, loss_function=cfg.loss_function, alpha_init=cfg.alpha_init,
                   action_spec=spec, target_entropy=cfg.target_entropy)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    updater = SoftUpdate(loss, tau=cfg.tau)
    opt_actor = torch.optim.Adam(C.actor_trainables(loss.actor_network_params, cfg), lr=cfg.lr_actor)
    opt_critic = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=cfg.lr_critic)
    opt_alpha = torch.optim.Adam([loss.log_alpha], lr=cfg.lr_alpha)
    return {"actor": mean, "head": head, "policy": policy, "loss": loss, "updater": updater,
            "opt_actor": opt_actor, "opt_critic": opt_critic, "opt_alpha": opt_alpha}


def check_config(cfg: SACConfig) -> None:
    """Refuse bad settings before anything runs (``BadInput``): the common checks, and the off-policy
    agents' exploration settings, which SAC does not use."""
    C.check_config(cfg)
    base = C.OffPolicyConfig()
    ignored = sorted(f.name for f in dataclasses.fields(base) if f.name.startswith("explore_")
                     and getattr(cfg, f.name) != getattr(base, f.name))
    if ignored:   # SAC explores by sampling its own policy: an exploration setting would be silently dropped
        raise C.BadInput(f"sac explores by its own policy (init_std, target_entropy); {', '.join(ignored)} "
                         f"do(es) not apply to it")


def train(cfg: SACConfig, out, resume: bool = False, progress: bool = True, log=None, rerun=None) -> dict:
    from torchrl.modules import TanhNormal

    check_config(cfg)
    C.seed_everything(cfg.seed, cfg.threads)
    init_state, prov_extra, pre_wall_s = C.warm_start(cfg, resume, log)
    a = make_agent(cfg, init_state)
    loss, head = a["loss"], a["head"]

    def behaviour(obs):
        loc, scale = head(obs)
        return TanhNormal(loc, scale, low=-2.0, high=2.0).sample().clamp(-2.0, 2.0)

    n_upd = [0]

    def update(batch) -> dict:
        # --- the algorithm: twin soft-Q critics, actor to max Q - alpha log pi, temperature to the target ---
        # (the actor and temperature wait for ``critic_warmup_updates`` critic steps, as in ddpg/td3)
        n_upd[0] += 1
        td = loss(batch)
        total = td["loss_actor"] + td["loss_qvalue"] + td["loss_alpha"]
        for k in ("opt_actor", "opt_critic", "opt_alpha"):
            a[k].zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(loss.parameters(), cfg.grad_clip)
        for k in (("opt_actor", "opt_critic", "opt_alpha") if n_upd[0] > cfg.critic_warmup_updates else ("opt_critic",)):
            a[k].step()
        a["updater"].step()
        return {"actor": float(td["loss_actor"].detach()), "critic": float(td["loss_qvalue"].detach())}

    parts = {"pre_wall_s": pre_wall_s, "provenance": prov_extra, "update_count": n_upd, "actor": a["actor"], "behaviour": behaviour, "noise": None,
             "modules": {"loss": loss, "opt_actor": a["opt_actor"], "opt_critic": a["opt_critic"],
                         "opt_alpha": a["opt_alpha"]}}
    return C.run_off_policy(AGENT, cfg, parts, update, out, resume=resume, progress=progress, log=log, rerun=rerun)
