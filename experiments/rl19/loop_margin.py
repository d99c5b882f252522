"""An actor's small-signal loop on the `fir` model, by frequency: the largest singular values of the
complementary sensitivity T = (I - G K)^-1 G K, of the controller K and of the sensitivity S = (I - G K)^-1.

K(f) is the actor's obs = 0 Jacobian J (4, 200) as a 50-lag filter on the sensors (as
``experiments/rl10/exact_descent.py`` and the shield use it); G(f) the model's secondary paths. Prints
max |T| over 70-150 Hz and where, |T| and |K| at 90.3 Hz (where the rig emulator's low-noise loops
ring), and max |S| outside 45-65 Hz. Session 19 (policies README, "Where the drive noise's robustness
lies") asked whether the model alone flags the loops that fail on the rig.

    .venv/bin/python experiments/rl19/loop_margin.py ACTOR [ACTOR ...]
"""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl10"))
from exact_descent import responses  # noqa: E402

from agents.mlp import load_actor  # noqa: E402
from agents.rl_common import OBS_DIM  # noqa: E402
from plants.registry import design_model_weights  # noqa: E402

RING_HZ = 90.3


def main(actors: list) -> None:
    f = np.arange(0.0, 500.01, 0.25)
    g, _, zk = responses(design_model_weights("fir"), f)
    eye = torch.eye(4, dtype=torch.complex128)
    at = int(np.argmin(abs(f - RING_HZ)))
    band, outside = (f >= 70) & (f <= 150), (f < 45) | (f > 65)
    for name in actors:
        actor, _ = load_actor(name)
        actor.eval()
        jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double()
        kf = torch.einsum("alj,fl->faj", jac.reshape(4, 50, 4).to(torch.complex128), zk)
        s = torch.linalg.inv(eye - g @ kf)
        sv_t = torch.linalg.svdvals(s @ g @ kf)[:, 0].numpy()
        sv_s = torch.linalg.svdvals(s)[:, 0].numpy()
        sv_k = torch.linalg.svdvals(kf)[:, 0].numpy()
        i, j = np.argmax(np.where(band, sv_t, 0)), np.argmax(np.where(outside, sv_s, 0))
        print(f"{name}: max|T| 70-150 Hz {sv_t[i]:.3f} at {f[i]:.1f} Hz; |T|({RING_HZ}) {sv_t[at]:.3f}; "
              f"|K|({RING_HZ}) {sv_k[at]:.2f}; max|S| outside 45-65 Hz {sv_s[j]:.2f} at {f[j]:.1f} Hz", flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    main(sys.argv[1:])
