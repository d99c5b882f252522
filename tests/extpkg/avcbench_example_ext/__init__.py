"""A tiny external controller package (test fixture): it registers ``ext-gain`` under the
entry-point group ``avcbench.controllers`` through ``avcbench_example_ext-0.1.0.dist-info``, exactly as
an installed distribution would. Put this folder on ``sys.path`` (PYTHONPATH) to "install" it."""
from __future__ import annotations

import numpy as np

from agents.base import Controller, DesignContext


class ExtGain(Controller):
    """u(n) = -0.01 * y(n-1): collocated feedback at a fixed gain below the shipped plant's small-gain limit (0.021)."""

    name = "ext-gain"

    def __init__(self, ctx: DesignContext | None = None):
        self.reset((ctx or DesignContext()).batch_size)

    def reset(self, batch_size: int) -> None:
        self._b = batch_size

    def step(self, sensors_v, reference_v=None):
        return -0.01 * np.asarray(sensors_v, dtype=np.float64)


def make_controller(ctx: DesignContext) -> Controller:
    return ExtGain(ctx)
