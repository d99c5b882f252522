"""Open-loop poles of the fir-designed LQG compensator outside the unit circle, by design options."""
import sys, json, itertools
import numpy as np
from agents.lqr import LQG
from agents.base import DesignContext
for e, s in itertools.product([float(v) for v in sys.argv[1].split(",")], [float(v) for v in sys.argv[2].split(",")]):
    ctrl = LQG(DesignContext(options={"effort_weight": e, "sensor_noise_v": s}))
    a = ctrl.frozen_state_space()[0]
    ev = np.linalg.eigvals(a)
    bad = ev[np.abs(ev) > 1]
    print(e, s, "radius", round(float(np.abs(ev).max()), 4), "unstable at Hz:", sorted(set(np.round(np.abs(np.angle(bad)) * 1000 / (2 * np.pi), 1))))
