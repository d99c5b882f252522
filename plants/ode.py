"""The paper's 3-DOF spring-mass-damper model of the rig (plant name ``ode``).

  M z''       = F + sum_i (Fc_i + Fb_i)
  Ixx theta'' = (Fc2 + Fc3) L1 - (Fc1 + Fc4) L2 + F y
  Iyy gamma'' = (Fc1 + Fc2) L3 - (Fc3 + Fc4) L4 - F x

with the rig's rigid-body parameters as a careful engineer would measure them (mass, inertias,
isolator stiffness and damping, geometry: ``plants.rig.RigParameters``) and none of what the model
lacks: no flexible modes, no coil lag, no latency, no hardening. Drives: 12.3 N/V; sensors:
acceleration at points 1..4, 1 V = 100 m/s^2. Built as a python-control state-space model and
discretised exactly (ZOH) at 1 kHz.
"""
from __future__ import annotations

import numpy as np

from plants.rig import RigParameters, exciter_map, point_map, rigid_matrices
from plants.statespace import StateSpacePlant


def ode_continuous(p: RigParameters = RigParameters()):
    """The continuous 3-DOF model as a ``control.StateSpace``: states [z, theta, gamma, and rates],
    inputs 5 drive volts, outputs 4 sensor volts."""
    import control

    m, k, c = rigid_matrices(p)
    t = point_map(p)[:, :3]                                     # (4, 3) points -> (z, theta, gamma)
    f_map = np.column_stack([exciter_map(p)[:3], t.T]) * p.force_per_volt  # (3, 5) N per V
    m_inv = np.linalg.inv(m)
    a = np.block([[np.zeros((3, 3)), np.eye(3)], [-m_inv @ k, -m_inv @ c]])
    b = np.vstack([np.zeros((3, 5)), m_inv @ f_map])
    c_out = p.sensor_volts_per_mps2 * t @ a[3:, :]
    d_out = p.sensor_volts_per_mps2 * t @ b[3:, :]
    return control.ss(a, b, c_out, d_out, inputs=["x0", "x1", "x2", "x3", "x4"],
                      outputs=["d1", "d2", "d3", "d4"])


def ode_discrete(p: RigParameters = RigParameters()):
    """ZOH discretisation of ``ode_continuous`` at ``p.fs_hz`` (a discrete ``control.StateSpace``)."""
    import control

    return control.c2d(ode_continuous(p), 1.0 / p.fs_hz, method="zoh")


def make_ode_plant(batch_size: int = 1, dtype=np.float64, params: RigParameters = RigParameters()) -> StateSpacePlant:
    """The ``ode`` plant, batched."""
    sysd = ode_discrete(params)
    return StateSpacePlant(sysd.A, sysd.B, sysd.C, sysd.D, batch_size=batch_size, dtype=dtype, name="ode",
                           fs_hz=params.fs_hz)
