"""Scratch: agents.rl_common.critic_gradient_check on critic-only training checkpoints given as paths (runs/rl4/NAME.ckpt, runs/rl9/c_crn.ckpt)."""
import sys, json, torch
from agents import rl_common as C, ddpg
torch.set_num_threads(1)
out = {}
for name in sys.argv[1:]:
    ck = torch.load(f"{name}", weights_only=False)
    cfg = C.config_from_dict(ddpg.DDPGConfig, ck["config"])
    a = ddpg.make_agent(cfg)
    a["loss"].load_state_dict(ck["state"]["loss"])
    a["loss"].value_network_params["module"].to_module(a["critic"])
    ex = max(cfg.explore_white_v, cfg.explore_sigma_init_v)
    r = C.critic_gradient_check(a["critic"], gamma=cfg.gamma, reward_scale=ck["extra"]["reward_scale"], explore_v=ex,
                                past_actions=cfg.critic_past_actions, observe=getattr(cfg, "observe", "sensors"))
    r["updates"] = ck["extra"]["updates"]
    out[name] = r
    print(name, r["updates"], round(r["cos_linear_actor"], 3), [round(x, 2) for x in r["cos_linear_actor_per_actuator"]],
          round(r["magnitude_ratio"], 3), round(r["cos_per_sample"], 3), flush=True)
json.dump(out, open("runs/check_all.json", "w"), indent=1)
