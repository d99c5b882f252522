"""A one-file controller template: copy this file, rename the class, write ``step``.

How a controller reaches the benchmark (``docs/adding_a_controller.md`` has the whole path):

1. Subclass ``agents.base.Controller``: set ``name`` and ``uses_reference``, write ``reset`` and
   ``step``. Arrays are numpy float64 and batched: B plants are stepped together.
2. Give it a constructor (or a factory function) that takes one ``agents.base.DesignContext``: what
   the controller may know (the design ``model`` name, the batch size, the sampling rate, its
   ``options``). It must not build or read the plant it runs on (``ctx.plant`` is for
   simulation-only oracles), so that mismatch studies stay honest.
3. Register it:
   - in an installed package, under the entry-point group ``avcbench.controllers``::

         [project.entry-points."avcbench.controllers"]
         my-ctrl = "my_package.my_module:MyController"

   - or in-process (tests, notebooks): ``agents.registry.register("my-ctrl", MyController)``.
4. Run it: ``avcbench evaluate my-ctrl --plant fir --scenario sim1``, or list ``my-ctrl`` under
   ``controllers`` in a suite file and run ``avcbench bench SUITE``: it gets a leaderboard row.

The example below is a collocated proportional feedback (each actuator drives against its own sensor's
last sample) whose gain is designed on the model: a fraction of the small-gain limit of the model's
actuator paths, so the loop is stable on the model whatever its phase. A sanity row, not a contender.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import N_ACTUATORS, N_SENSORS, Controller, DesignContext
from plants.errors import BadInput


def small_gain_limit(taps: np.ndarray, n_fft: int = 2048) -> float:
    """1 / max over frequency of the largest singular value of the 4x4 actuator-to-sensor frequency
    response of FIR ``taps`` (4 outputs, 5 inputs: x0, x1..x4; N taps). A feedback gain below it keeps
    the loop stable on that model (small-gain theorem)."""
    g = np.fft.rfft(np.asarray(taps)[:, 1:, :], n=n_fft, axis=-1)       # (4, 4, F)
    sv = np.linalg.svd(np.moveaxis(g, -1, 0), compute_uv=False)         # (F, 4)
    return float(1.0 / np.max(sv))


class TemplateController(Controller):
    """Collocated proportional feedback ``u(n) = -gain * y(n-1)`` (per channel), in volts, with
    ``gain = fraction * small_gain_limit(design model)``.

    Options (``DesignContext.options``; unknown keys are refused):
        fraction: of the small-gain limit, in (0, 1) for guaranteed stability on the model (default 0.5).
    """

    name = "template"
    uses_reference = False     # True: step() also receives the exciter drive x0(n) (B,) V

    OPTIONS = {"fraction": 0.5}

    def __init__(self, ctx: DesignContext | None = None):
        from plants.registry import design_model_weights

        ctx = ctx or DesignContext()
        unknown = sorted(set(ctx.options) - set(self.OPTIONS))
        if unknown:
            raise BadInput(f"controller {self.name}: unknown option(s) {', '.join(unknown)}; "
                           f"accepted: {', '.join(self.OPTIONS)}")
        opts = {**self.OPTIONS, **ctx.options}
        fraction = float(opts["fraction"])
        if not 0 < fraction < 1:
            raise BadInput(f"controller {self.name}: option fraction must lie in (0, 1), got {opts['fraction']!r}")
        # Design step: only the design model (ctx.model), never the plant the controller runs on.
        taps = design_model_weights(ctx.model)       # (4, 5, N) FIR taps of the design model
        self.gain = fraction * small_gain_limit(taps)
        self.reset(ctx.batch_size)
    def reset(self, batch_size: int) -> None:
        """Forget all state; prepare for ``batch_size`` plants."""
        self._b = int(batch_size)
        self._peak_v = 0.0

    def step(self, sensors_v: np.ndarray, reference_v: np.ndarray | None = None) -> np.ndarray:
        """y(n-1) (B, 4) V -> u(n) (B, 4) V. The loop clips u to +-2 V after this returns."""
        y = np.asarray(sensors_v, dtype=np.float64).reshape(-1, N_SENSORS)
        u = -self.gain * y[:, :N_ACTUATORS]
        self._peak_v = max(self._peak_v, float(np.max(np.abs(u), initial=0.0)))
        return u

    def info(self) -> dict[str, Any]:
        """JSON-safe diagnostics that land in the evaluation result's ``controller_info``."""
        return {"gain": self.gain, "peak_drive_v": self._peak_v}
