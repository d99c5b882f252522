"""Diagnostic (scratch): is the critic's action gradient the true one?  Open loop (actor ~ 0), FIR plant:
dQ/da_n = -2 * scale * sum_k gamma^k G_k^T y(n+k)  (sample estimate).  Compares per-sample cosine and the
projection onto the observation (what moves a linear-in-obs actor): M = mean_n g_n s_n^T."""
import sys, torch, numpy as np
from agents import rl_common as C, ddpg
from plants.fir import load_fir_plant
from plants.envs import make_env
torch.set_num_threads(1)
ck = torch.load(sys.argv[1], weights_only=False)
cfg = C.config_from_dict(ddpg.DDPGConfig, ck["config"])
scale = ck["extra"]["reward_scale"]
a = ddpg.make_agent(cfg)
a["loss"].load_state_dict(ck["state"]["loss"])
critic = a["critic"]
# the loss holds the params functionally; copy them into the module
params = a["loss"].value_network_params
params["module"].to_module(critic)
G = load_fir_plant().weights[:, 1:, :]        # (4 out, 4 act, 50)
B, N, K = 64, 3000, 50
env = make_env("fir", batch_size=B, scenario="noise", seed=777, max_steps=10**6)
noise = C.BandNoise(B, cfg.explore_sigma_init_v, cfg.explore_sigma_init_v, 1, cfg.explore_band_hz, seed=99, white_v=cfg.explore_white_v)
td = env.reset()
obs, act, ys = [], [], []
past = torch.zeros(B, 200); pasts = []
for n in range(N):
    u = noise.next()
    td.set("action", u)
    out, td = env.step_and_maybe_reset(td)
    obs.append(out["observation"]); act.append(u); ys.append(out["next", "observation"][:, :4])
    pasts.append(past); past = torch.cat([u, past[:, :-4]], 1)
obs, act, ys, pasts = torch.stack(obs), torch.stack(act), torch.stack(ys).numpy(), torch.stack(pasts)
g = cfg.gamma
gt = np.zeros((N - K, B, 4))
for k in range(K):
    gt += (g ** k) * np.einsum("oa,nbo->nba", G[:, :, k], ys[k:N - K + k])
gt *= -2 * scale
o = obs[:N - K].reshape(-1, 200); aa = act[:N - K].reshape(-1, 4).clone().requires_grad_(True)
extra = [pasts[:N - K].reshape(-1, 200)] if cfg.critic_past_actions else []
q = critic(o, aa, *extra)
gc, = torch.autograd.grad(q.sum(), aa)
gc = gc.numpy().reshape(N - K, B, 4)
def cos(x, y): return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))
print("per-sample cosine:", round(cos(gc, gt), 3), " |critic|/|true| rms:", float(np.sqrt((gc**2).mean() / (gt**2).mean())))
s = obs[:N - K].numpy()
Mt = np.einsum("nba,nbs->as", gt, s) / s.shape[0] / B
Mc = np.einsum("nba,nbs->as", gc, s) / s.shape[0] / B
print("obs-projected cosine (linear actor's gradient):", round(cos(Mc, Mt), 3), " ratio", float(np.linalg.norm(Mc) / np.linalg.norm(Mt)))
for i in range(4):
    print(f"  actuator {i+1}: cos {cos(Mc[i], Mt[i]):.3f}")
def mt(gamma):
    x = np.zeros((N - K, B, 4))
    for k in range(K):
        x += (gamma ** k) * np.einsum("oa,nbo->nba", G[:, :, k], ys[k:N - K + k])
    return np.einsum("nba,nbs->as", x, s)
ref = mt(1.0)
for gm in (0.99, 0.95, 0.9, 0.8, 0.5):
    print(f"gamma {gm}: cos(M_gamma, M_1) = {cos(mt(gm), ref):.3f}")
print("|G_0| / |G|:", float(np.linalg.norm(G[:, :, 0]) / np.linalg.norm(G)), " energy by lag 0..9:", np.round((G**2).sum((0,1))[:10] / (G**2).sum(), 3).tolist())
