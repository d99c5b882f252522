"""What an exact critic at discount gamma tells a linear actor on `fir`, against the true gradient.

For the loop u = J obs (J (4, 200) V/V) under the training exciter, a critic that knew Q_gamma of the
current loop exactly would give DDPG the deterministic policy gradient

    grad_gamma = -2 Re sum_f Phi(f) H_gamma(f)^H Y(f) O(f)^H,

with Y = (I - G K)^-1 X the sensors, O the observation (Y at lags 1..50), and H_gamma(f) =
sum_k gamma^k h_k e^{-j w k} the closed-loop response from a drive to the sensors (policy reacting)
with its impulse response discounted: H(z) = (I - G K)^-1 G at z = e^{j w} / gamma. At gamma = 1 this
is minus the gradient of the steady-state cost (checked below against autograd). For each actor it
prints, per gamma, the cosine with the true descent direction and the rate at which a unit step
along grad_gamma moves the modulus of each loop pole above 0.99 (> 0: outwards, towards the bound).

    .venv/bin/python experiments/rl10/horizon_gradient.py [--drive-v V] [ACTOR.pt ...]

With ``--drive-v V`` the loop also carries white drive noise of V RMS on each drive (the runs'
`explore_white_v`), and both the true cost and the DPG direction count it: the states then hold
broadband energy, so the critic's gradient sees loop poles outside the exciter's band. For a linear
loop with additive noise, the off-policy DPG direction of an exact gamma = 1 critic is the gradient of
this total cost (the future noise adds to Q a term independent of the state and action).

Without arguments it uses the linear actor of `exact_descent.py` after 20 steps (|J| 0.2, a pole at
0.9923 near 48 Hz).
"""
import sys

import numpy as np
import torch

from agents.rl_common import linear_loop_matrix
from exact_descent import FS, STEP, pole_gradients, radius, responses, sensor_power
from plants.registry import design_model_weights
from plants.scenarios import NOISE_BAND_HZ, NOISE_RMS_V
from scipy.signal import butter, sosfreqz

GAMMAS = (0.95, 0.99, 0.999, 1.0)


def setup(w):
    f = np.linspace(0.0, FS / 2, 40001)
    sos = butter(4, list(NOISE_BAND_HZ), btype="bandpass", fs=FS, output="sos")
    phi = np.abs(sosfreqz(sos, worN=f, fs=FS)[1]) ** 2
    phi *= NOISE_RMS_V ** 2 / phi.sum()
    band = phi > phi.max() * 1e-8
    return f[band], torch.from_numpy(phi[band])


def dpg_gradient(jac: torch.Tensor, w: np.ndarray, f: np.ndarray, phi: torch.Tensor, gamma: float,
                 drive: bool = False) -> torch.Tensor:
    """(4, 200) the DPG direction an exact gamma-critic gives (ascent on Q = descent on the cost);
    ``drive``: the source is unit white noise on each drive (phi its power per grid point), not the
    exciter."""
    k = np.arange(w.shape[-1])
    zinv = np.exp(-2j * np.pi * np.outer(f, k) / FS)                      # (F, L) e^{-jwk}
    z1 = np.exp(-2j * np.pi * np.outer(f, np.arange(1, 51)) / FS)         # (F, 50) lags 1..50
    c = torch.complex128
    jl = jac.reshape(4, 50, 4).to(c)
    g = torch.from_numpy(np.einsum("oak,fk->foa", w[:, 1:, :], zinv))
    x = torch.from_numpy(np.einsum("ok,fk->fo", w[:, 0, :], zinv))
    kf = torch.einsum("alj,fl->faj", jl, torch.from_numpy(z1))
    eye = torch.eye(4, dtype=c)
    src = g if drive else x.unsqueeze(-1)                                  # (F, 4, C) source columns
    y = torch.linalg.solve(eye - g @ kf, src)                             # (F, 4, C)
    g_g = torch.from_numpy(np.einsum("oak,fk->foa", w[:, 1:, :], zinv * gamma ** k))
    k_g = torch.einsum("alj,fl->faj", jl, torch.from_numpy(z1 * gamma ** np.arange(1, 51)))
    h_g = torch.linalg.solve(eye - g_g @ k_g, g_g)                        # (F, 4 sens, 4 act)
    a = torch.einsum("fsa,fsc->fac", h_g.conj(), y)                       # H^H Y (F, 4 act, C)
    o = torch.einsum("fjc,fl->fljc", y, torch.from_numpy(z1)).reshape(len(f), 200, -1)
    return -2 * torch.einsum("f,fac,foc->ao", phi.to(c), a, o.conj()).real


def report(name: str, jac: torch.Tensor, w, f, phi, drive_v: float = 0.0) -> None:
    j = jac.clone().requires_grad_(True)
    cost = sensor_power(j, *responses(w, f), phi).sum()
    if drive_v > 0:
        fw = np.linspace(0.0, FS / 2, 4001)
        wn = torch.full((len(fw),), drive_v ** 2 / len(fw))
        gw, _, zw = responses(w, fw)
        cost = cost + sensor_power(j, gw, gw, zw, wn).sum()
    true_desc = -torch.autograd.grad(cost, j)[0]
    r, fr = radius(jac.numpy(), w)
    ev = np.linalg.eigvals(linear_loop_matrix(jac.numpy(), w))
    poles = sorted({(round(float(abs(e)), 4), round(float(abs(np.angle(e))) * FS / (2 * np.pi), 1))
                    for e in ev if abs(e) > 0.99}, reverse=True)
    grads = pole_gradients(jac.numpy(), w, 0.99)
    print(f"\n{name}: |J| {jac.norm().item():.3f}, radius {r:.4f} at {fr:.1f} Hz; poles > 0.99: {poles}")
    print("gamma   cos(grad_gamma, true descent)   d|pole|/d(step) per pole above 0.99 (x1e3, order as above)")
    for gamma in GAMMAS:
        d = dpg_gradient(jac, w, f, phi, gamma)
        if drive_v > 0:
            d = d + dpg_gradient(jac, w, fw, wn, gamma, drive=True)
        cos = float((d * true_desc).sum() / (d.norm() * true_desc.norm()))
        u = (d / d.norm()).numpy()
        rates = [1e3 * float((gr * u).sum()) for gr in grads]
        print(f"{gamma:<7} {cos:+.3f}                          " + " ".join(f"{v:+.2f}" for v in rates))


def main(paths, drive_v: float = 0.0) -> None:
    torch.set_default_dtype(torch.float64)
    w = design_model_weights("fir")
    f, phi = setup(w)
    actors = []
    if not paths:
        jac = torch.zeros(4, 200)
        g, x, zk = responses(w, f)
        for _ in range(20):
            j = jac.clone().requires_grad_(True)
            grad, = torch.autograd.grad(sensor_power(j, g, x, zk, phi).sum(), j)
            jac = (jac - STEP * grad / grad.norm()).detach()
        actors.append(("exact descent, step 20", jac))
    for p in paths:
        from agents.mlp import load_actor

        actor, _ = load_actor(p)
        jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(200)).double()
        actors.append((p, jac))
    for name, jac in actors:
        report(name, jac, w, f, phi, drive_v)


if __name__ == "__main__":
    args = sys.argv[1:]
    v = 0.0
    if args[:1] == ["--drive-v"]:
        v, args = float(args[1]), args[2:]
    main(args, v)
