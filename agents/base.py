"""The controller interface: small and batched, like gymnasium's env contract.

At loop sample n a controller is given the newest sensor sample it can know, ``sensors_v`` = y(n-1)
(B, 4) volts, and, if it declares ``uses_reference``, the exciter drive x0(n) (B,) volts (a drive or
tachometer signal is available on a rig at the same instant it is applied). It returns the four
actuator drives u(n) (B, 4) volts. The loop then clips u(n) to +-``DRIVE_LIMIT_V`` and applies
[x0(n), u(n)] to the plant, which answers y(n).

A controller never reaches into the plant it runs on: what it may know about the plant (a design
model, or, for simulation-only oracles, the true plant) is handed to its constructor explicitly in a
``DesignContext``, so mismatch studies are honest by construction (safe-control-gym's split).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

N_SENSORS = 4
N_ACTUATORS = 4
DRIVE_LIMIT_V = 2.0  # the paper's hardware limit on every actuator drive


@dataclass(frozen=True)
class DesignContext:
    """What a controller is told when it is built.

    model: name of the design model model-based controllers are given (default ``fir``: the plant
        identified from the shipped rig records, never the truth unless the truth is ``fir``).
    plant: name of the plant the controller will run on. Only simulation-only oracles (``lqr``,
        ``bound``) may use it to build the true plant; everything else must ignore it.
    scenario: name of the exciter scenario (oracles such as ``bound`` may use it).
    batch_size: B, the number of plants stepped together.
    seed: the evaluation seed (the same seed makes the same exciter signal).
    fs_hz: sampling and control rate.
    options: controller-specific options (e.g. {"mu": 0.1}); unknown keys must be refused.
    """

    model: str = "fir"
    plant: str = "fir"
    scenario: str = "sim1"
    batch_size: int = 1
    seed: int = 0
    fs_hz: float = 1000.0
    options: dict[str, Any] = field(default_factory=dict)


class Controller:
    """Base class. Subclasses set ``name`` and override ``reset`` and ``step``.

    Arrays are numpy float64; shapes are batched (B rows)."""

    name: str = "controller"
    uses_reference: bool = False  # True: step() receives the exciter drive x0(n)

    def reset(self, batch_size: int) -> None:
        """Forget all state; prepare for ``batch_size`` plants."""
        raise NotImplementedError

    def step(self, sensors_v: np.ndarray, reference_v: np.ndarray | None = None) -> np.ndarray:
        """One control sample: y(n-1) (B, 4) [and x0(n) (B,)] in volts -> u(n) (B, 4) volts."""
        raise NotImplementedError

    def info(self) -> dict[str, Any]:
        """Diagnostics recorded in the evaluation result (e.g. {"diverged": False}). JSON-safe."""
        return {}


class NoControl(Controller):
    """``none``: all actuator drives zero (the uncontrolled reference)."""

    name = "none"

    def __init__(self, ctx: DesignContext | None = None):
        if ctx is not None and ctx.options:
            from plants.errors import BadInput

            raise BadInput(f"controller 'none' takes no options, got {', '.join(sorted(ctx.options))}")
        self._b = (ctx.batch_size if ctx else 1)

    def reset(self, batch_size: int) -> None:
        self._b = batch_size

    def step(self, sensors_v, reference_v=None):
        return np.zeros((np.shape(sensors_v)[0], N_ACTUATORS))
