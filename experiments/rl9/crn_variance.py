"""Variance of a row's 1-step and 50-step reward sums on fir, raw and with the cross-row reward
(rl_common.leave_one_out): 6 rows, 2 exciter groups, rows 1 and 4 driven by white noise of V volts RMS,
the others at zero.

    .venv/bin/python experiments/rl9/crn_variance.py
"""
import torch

from agents import rl_common as C
from plants.envs import make_env

for drive_v in (0.1, 0.01):
    env = make_env("fir", batch_size=6, scenario="noise", seed=3, max_steps=10**6, exciter_groups=2)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    raw, stored = [], []
    for _ in range(3000):
        u = torch.zeros(6, 4)
        u[1] = drive_v * torch.randn(4, generator=g)
        u[4] = drive_v * torch.randn(4, generator=g)
        td.set("action", u)
        td = env.step(td)
        r = td.get(("next", "reward"))
        raw.append(r)
        stored.append(C.leave_one_out(r, 2))
        td = td.get("next")
    raw, stored = torch.stack(raw)[200:, :, 0], torch.stack(stored)[200:, :, 0]
    for n in (1, 50):
        rv = float(raw.unfold(0, n, 1).sum(-1)[:, 1].var())
        sv = float(stored.unfold(0, n, 1).sum(-1)[:, 1].var())
        print(f"drive {drive_v} V, {n}-step sums: raw variance {rv:.4g}, cross-row {sv:.4g}, ratio {sv / rv:.4f}")
