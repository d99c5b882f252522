"""How far the discounted return's action gradient points from the undiscounted one on `fir`.

With the actor at zero (the open loop every pure-RL run starts from), a drive change at step n moves
the sensors at n + k by the FIR's secondary-path taps G_k. The critic of a run with discount gamma
learns dQ/da_n = -2 sum_k gamma^k G_k^T y(n + k) (``agents.rl_common.exact_action_gradient``); the
mean-square vibration a controller should lower is the gamma = 1 sum. `fir`'s secondary paths carry
most of their energy at lags 40-49, where 0.95^k is 0.08-0.13, so the discount changes the phase of
the path the gradient "sees". Prints, for each gamma:

- per frequency (Hz), the worst-aligned eigenvalue cosine of S_gamma^H S (the FxLMS convergence
  condition: < 0 means the gradient step raises the vibration at that frequency);
- the cosine between the gamma and the gamma = 1 gradients projected on a linear actor's gain
  (mean of g obs^T over the training exciter with 0.1 V white drives, 64 rows x 3,000 steps).

    .venv/bin/python experiments/rl10/discount_bias.py
"""
import numpy as np
import torch

from agents.rl_common import N_ACT, discounted_path_alignment, exact_action_gradient
from plants.envs import make_env
from plants.registry import make_plant

GAMMAS = (0.9, 0.95, 0.98, 0.99, 0.995, 1.0)


def main() -> None:
    weights = make_plant("fir").weights
    freqs = np.arange(46.0, 65.0, 1.0)
    print("worst eigenvalue cosine of S_gamma^H S per frequency (< 0: the step raises vibration there)")
    print("gamma  " + " ".join(f"{f:5.0f}" for f in freqs))
    for g in GAMMAS:
        print(f"{g:<6} " + " ".join(f"{c:+5.2f}" for c in discounted_path_alignment(weights, g, freqs)))

    batch, steps = 64, 3000
    env = make_env("fir", batch_size=batch, scenario="noise", seed=777, max_steps=10**9)
    rng = torch.Generator().manual_seed(777)
    td = env.reset()
    obs, ys = [], []
    for _ in range(steps):
        td.set("action", 0.1 * torch.randn(batch, N_ACT, generator=rng))
        out, td = env.step_and_maybe_reset(td)
        obs.append(out.get("observation"))
        ys.append(out.get(("next", "observation"))[:, :N_ACT])
    y = torch.stack(ys).double().numpy()
    s = torch.stack(obs).double().numpy()
    ref = None
    print("\ngamma  cos(linear-actor gradient, gamma=1 gradient)  per actuator")
    for g in reversed(GAMMAS):
        grad = exact_action_gradient(weights, y, g)
        m = np.einsum("nba,nbs->as", grad, s[:grad.shape[0]])
        if ref is None:
            ref = m
        c = [float((m[i] * ref[i]).sum() / np.sqrt((m[i] ** 2).sum() * (ref[i] ** 2).sum())) for i in range(N_ACT)]
        tot = float((m * ref).sum() / np.sqrt((m ** 2).sum() * (ref ** 2).sum()))
        print(f"{g:<6} {tot:+.3f}   " + " ".join(f"{x:+.3f}" for x in c))


if __name__ == "__main__":
    main()
