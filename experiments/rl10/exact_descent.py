"""Gradient descent on the exact steady-state cost of a linear sensor-feedback actor on `fir`: where the
true gradient, not a critic's, takes the paper's controller structure from zero.

The actor is linear, u(n) = J obs(n), obs(n) = [y(n-1), ..., y(n-50)] (J (4, 200) V/V, the obs = 0
Jacobian every shield and `linear_loop_radius` use). For a stable loop the mean-square sensor signal
under the training exciter (`noise`: 50-60 Hz, 4th-order Butterworth, 0.30 V RMS) is

    cost(J) = sum_f Phi(f) ||(I - G(f) K(f))^-1 X(f)||^2 df,   K(f) = sum_k J_k e^{-j 2 pi f (k+1) / fs},

with G the secondary paths and X the exciter's path (the model's taps). Descent: normalised steps of
``STEP`` (Frobenius norm of the change of J) along -grad cost, from J = 0, stopping when the loop's
spectral radius (`linear_loop_matrix`) would exceed ``RADIUS_MAX``; then a tangent step (the gradient
less its components along the moduli of every pole within 0.005 of the bound, then halved up to six
times while it still crosses), as the shield does. Prints, every few steps, |J|, the
training cost's reduction, the per-sensor RMS reduction under sim1's three tones, the worst PSD-peak
reduction at those tones (sensor x tone), and the loop's dominant pole.

With DRIVE_V > 0 the cost also counts white drive noise of DRIVE_V RMS on each of the four drives
(the runs' `explore_white_v`), added at the actor's output: + sum_f (DRIVE_V^2 / F) ||(I - G K)^-1 G||_F^2
over the whole 0-500 Hz grid. That is the energy by which a learned critic can see a lightly damped
loop pole outside the exciter's band.

    .venv/bin/python experiments/rl10/exact_descent.py [STEPS] [DRIVE_V]
"""
import sys

import numpy as np
import torch
from scipy.signal import butter, sosfreqz

from agents.rl_common import linear_loop_matrix
from plants.registry import design_model_weights
from plants.scenarios import NOISE_BAND_HZ, NOISE_RMS_V, SIM1_AMPS_V, SIM1_TONES_HZ

FS = 1000.0
STEP = 0.01
RADIUS_MAX = 0.999
torch.set_default_dtype(torch.float64)


def responses(w: np.ndarray, f: np.ndarray):
    """G(f) (F, 4, 4) secondary paths, X(f) (F, 4) exciter path, and z^-(k+1) (F, 50) for K(f)."""
    k = np.arange(w.shape[-1])
    z = np.exp(-2j * np.pi * np.outer(f, k) / FS)                    # (F, L)
    g = np.einsum("oak,fk->foa", w[:, 1:, :], z)
    x = np.einsum("ok,fk->fo", w[:, 0, :], z)
    zk = np.exp(-2j * np.pi * np.outer(f, np.arange(1, 51)) / FS)     # (F, 50) lags 1..50
    return torch.from_numpy(g), torch.from_numpy(x), torch.from_numpy(zk)


def sensor_power(jac: torch.Tensor, g, x, zk, weight) -> torch.Tensor:
    """(4,) sum_f weight(f) |((I - G K)^-1 X)_o|^2; with x = G (F, 4, 4), the sum over the drives'
    columns (white drive noise of unit power per grid point)."""
    kf = torch.einsum("alj,fl->faj", jac.reshape(4, 50, 4).to(torch.complex128), zk)   # (F, 4 act, 4 sens)
    rhs = x.unsqueeze(-1) if x.dim() == 2 else x
    s = torch.linalg.solve(torch.eye(4, dtype=torch.complex128) - g @ kf, rhs)
    return (weight.view(-1, 1, 1) * s.abs() ** 2).sum((0, 2))


def worst_peak(jac: torch.Tensor, gt, xt, zt) -> float:
    """The worst PSD-peak reduction % over the 4 sensors and sim1's 3 tones: a linear loop scales the
    PSD at a tone by |((I - G K)^-1 X)_o|^2 / |X_o|^2."""
    kf = torch.einsum("alj,fl->faj", jac.reshape(4, 50, 4).to(torch.complex128), zt)
    s = torch.linalg.solve(torch.eye(4, dtype=torch.complex128) - gt @ kf, xt.unsqueeze(-1)).squeeze(-1)
    return float((100 * (1 - s.abs() ** 2 / xt.abs() ** 2)).min())


def radius(jac: np.ndarray, w: np.ndarray):
    ev = np.linalg.eigvals(linear_loop_matrix(jac, w))
    i = int(np.argmax(np.abs(ev)))
    return float(np.abs(ev[i])), float(abs(np.angle(ev[i])) * FS / (2 * np.pi))


def pole_gradients(jac: np.ndarray, w: np.ndarray, above: float) -> list:
    """d|lambda|/dJ (4, 200) of every pole with |lambda| > ``above`` (first-order eigenvalue
    perturbation: the loop matrix depends on J through its rows 0-3 (G_0 J) and 200-203 (J))."""
    from scipy.linalg import eig

    m = linear_loop_matrix(jac, w)
    lam, vl, vr = eig(m, left=True, right=True)
    out = []
    for i in np.flatnonzero(np.abs(lam) > above):
        if lam[i].imag < -1e-12:
            continue                                             # its conjugate gives the same gradient
        lv, rv = vl[:, i], vr[:, i]
        a = lv[:4].conj() @ w[:, 1:, 0] + lv[200:204].conj()    # (4,) row acting on dJ
        dl = np.outer(a, rv[:200]) / (lv.conj() @ rv)           # d lambda / dJ_ij
        out.append(np.real(np.conj(lam[i]) / abs(lam[i]) * dl))
    return out


def main(steps: int = 400, drive_v: float = 0.0) -> None:
    w = design_model_weights("fir")
    f = np.linspace(0.0, FS / 2, 40001)                              # 0.0125 Hz grid
    sos = butter(4, list(NOISE_BAND_HZ), btype="bandpass", fs=FS, output="sos")
    phi = np.abs(sosfreqz(sos, worN=f, fs=FS)[1]) ** 2
    phi *= NOISE_RMS_V ** 2 / phi.sum()
    band = phi > phi.max() * 1e-8
    g, x, zk = responses(w, f[band])
    phi_t = torch.from_numpy(phi[band])
    gt, xt, zt = responses(w, np.array(SIM1_TONES_HZ))
    tone_w = torch.tensor(SIM1_AMPS_V) ** 2 / 2
    if drive_v > 0:
        fw = f[::10]                                                 # 0.125 Hz grid for the broadband term
        gw, _, zw = responses(w, fw)
        wn = torch.full((len(fw),), drive_v ** 2 / len(fw))

        def train_cost(j):
            return sensor_power(j, g, x, zk, phi_t).sum() + sensor_power(j, gw, gw, zw, wn).sum()
    else:
        def train_cost(j):
            return sensor_power(j, g, x, zk, phi_t).sum()
    jac = torch.zeros(4, 200)
    p0 = train_cost(jac).item()
    t0 = sensor_power(jac, gt, xt, zt, tone_w)
    print(f"{'step':>5} {'|J|':>6} {'cost red %':>10}  sim1 RMS red % (4 sensors)  worst peak %   radius at Hz")
    for it in range(steps + 1):
        j = jac.clone().requires_grad_(True)
        cost = train_cost(j)
        grad, = torch.autograd.grad(cost, j)
        if it % 20 == 0 or it == steps:
            rms = 100 * (1 - torch.sqrt(sensor_power(jac, gt, xt, zt, tone_w) / t0))
            r, fr = radius(jac.numpy(), w)
            print(f"{it:5d} {jac.norm().item():6.3f} {100 * (1 - cost.item() / p0):10.2f}  "
                  + " ".join(f"{v:5.1f}" for v in rms.tolist()) + f"  {worst_peak(jac, gt, xt, zt):10.1f}"
                  + f"   {r:.4f} at {fr:5.1f}")
        step = -STEP * grad / grad.norm()
        cand = jac + step
        r, _ = radius(cand.numpy(), w)
        if r > RADIUS_MAX:
            # tangent: remove the component along the gradient of the dominant pole's modulus
            d = step.clone()
            basis = []
            for gr in pole_gradients(jac.numpy(), w, RADIUS_MAX - 0.005):
                gr = torch.from_numpy(gr)
                for b in basis:
                    gr = gr - (gr * b).sum() * b
                if gr.norm() > 1e-12:
                    basis.append(gr / gr.norm())
            for b in basis:
                d = d - (d * b).sum() * b
            d = STEP * d / d.norm().clamp_min(1e-30)
            for _ in range(6):                       # then as the shield's "project": shorter steps
                cand = jac + d
                if radius(cand.numpy(), w)[0] <= RADIUS_MAX:
                    break
                d = d / 2
            if radius(cand.numpy(), w)[0] > RADIUS_MAX:
                r, fr = radius(jac.numpy(), w)
                rms = 100 * (1 - torch.sqrt(sensor_power(jac, gt, xt, zt, tone_w) / t0))
                print(f"{it:5d} {jac.norm().item():6.3f} {100 * (1 - cost.item() / p0):10.2f}  "
                      + " ".join(f"{v:5.1f}" for v in rms.tolist()) + f"  {worst_peak(jac, gt, xt, zt):10.1f}"
                      + f"   {r:.4f} at {fr:5.1f}  stopped: "
                      "every shortened tangent step crosses the bound")
                break
        jac = cand.detach()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 400, float(sys.argv[2]) if len(sys.argv) > 2 else 0.0)
