"""The rig emulator (plant name ``rig``): the stand-in for the paper's hardware.

Results obtained on it are *emulated experiments*, never measurements. It is deliberately richer than
every model a controller is trained on:

- a plate (mass ``mass_kg``, inertias ``ixx_kgm2``/``iyy_kgm2``) on four rubber isolators at its
  corners: rigid-body heave, roll and pitch (the paper's 3-DOF model);
- four flexible bending modes (``flex_*``), one of them inside 50-60 Hz and lightly damped (2 %);
- the exciter off-centre at (``exciter_x_m``, ``exciter_y_m``);
- five electrodynamic drives (exciter + four actuators at the isolators), 12.3 N/V, each with coil
  dynamics: a first-order force lag of time constant ``coil_tau_s``;
- one sample of loop latency: the drives commanded at sample n act during sample n+1;
- isolators that harden at large amplitude: restoring force k w (1 + beta w^2 / (1 + beta w^2 / h)),
  cubic at moderate amplitude, the added stiffness saturating at h k (a rubber mount against its stop);
- accelerometers above the isolators, 1 mV = 0.1 m/s^2, white noise and 16-bit quantisation.

The linear part is discretised exactly (zero-order hold, python-control ``c2d``) at 1 kHz; the cubic
isolator force enters as an extra input held over the sample. Every parameter lives in
``RigParameters`` below, the one documented place.

Geometry and numbering follow the paper's equations: point 1 (-L3, -L2), 2 (-L3, +L1),
3 (+L4, +L1), 4 (+L4, -L2); heave z up, roll theta about X (moment +y F), pitch gamma about Y
(moment -x F); the vertical displacement of point (x, y) is z + y theta - x gamma.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from plants.base import Plant

ACCEL_PER_VOLT = 100.0  # m/s^2 per sensor volt (1 mV = 0.1 m/s^2)
FORCE_PER_VOLT = 12.3   # N per drive volt


@dataclass(frozen=True)
class RigParameters:
    """All physical parameters of the emulated rig (SI units unless the name says otherwise)."""

    fs_hz: float = 1000.0
    # rigid body: a 0.6 m x 0.4 m steel plate with fixtures
    mass_kg: float = 12.0
    ixx_kgm2: float = 0.17   # roll inertia about X
    iyy_kgm2: float = 0.38   # pitch inertia about Y
    l1_m: float = 0.16       # +y lever arm of points 2, 3
    l2_m: float = 0.14       # -y lever arm of points 1, 4
    l3_m: float = 0.22       # -x lever arm of points 1, 2
    l4_m: float = 0.26       # +x lever arm of points 3, 4
    exciter_x_m: float = 0.07
    exciter_y_m: float = 0.045
    # rubber isolators (one per corner): linear stiffness, damping, cubic hardening coefficient
    isolator_k_npm: float = 40_000.0
    isolator_c_nspm: float = 60.0
    isolator_beta_per_m2: float = 4.0e5   # k*beta*w^3: +40 % stiffness at w = 1 mm
    isolator_hardening_max: float = 3.0   # the hardening saturates: stiffness at most (1 + max) k
    # flexible bending modes: frequency (Hz), damping ratio, modal mass (kg), and mode shape at
    # points 1..4 and at the exciter (unit-free, the modal displacement seen there)
    flex_freq_hz: tuple = (38.0, 54.3, 91.0, 137.0)
    flex_damping: tuple = (0.025, 0.03, 0.02, 0.03)
    flex_modal_mass_kg: tuple = (3.0, 3.0, 3.0, 3.0)
    flex_shape_points: tuple = (
        (0.9, -1.0, 0.85, -1.05),   # torsion
        (0.75, 0.6, 0.7, 0.85),     # first bending (in band): corners in phase, centre opposite
        (0.8, -0.9, -1.0, 0.7),     # bending across
        (0.6, -0.5, 0.7, -0.8),
    )
    flex_shape_exciter: tuple = (0.25, -1.1, 0.3, 0.45)
    # drives: force per volt, coil time constants (exciter, actuators 1..4)
    force_per_volt: float = FORCE_PER_VOLT
    coil_tau_s: tuple = (0.0008, 0.0012, 0.0012, 0.0013, 0.0011)
    latency_samples: int = 1
    # accelerometers
    sensor_volts_per_mps2: float = 1.0 / ACCEL_PER_VOLT
    sensor_noise_v: float = 0.0004           # white noise RMS per sensor
    adc_bits: int = 16
    adc_range_v: float = 10.0                # +-10 V full scale
    quantise: bool = True

    def points_xy(self) -> np.ndarray:
        """(4, 2) isolator/actuator/sensor coordinates (x, y) in m, points 1..4."""
        return np.array([[-self.l3_m, -self.l2_m], [-self.l3_m, self.l1_m],
                         [self.l4_m, self.l1_m], [self.l4_m, -self.l2_m]])


@dataclass
class RigModel:
    """The rig's continuous and discrete matrices. States: [q (7), q' (7), coil forces (5)].

    Generalised coordinates q = [z, theta, gamma, flex modes 1..4]. Inputs of the discrete model:
    5 drive volts (already delayed), then 4 nonlinear isolator forces (N, held over the sample).
    Outputs: 4 sensor volts (noise-free, unquantised). ``disp`` (4, n) maps the state to the
    isolator displacements (m)."""

    params: RigParameters
    a_c: np.ndarray
    b_c: np.ndarray
    c_acc: np.ndarray
    d_acc: np.ndarray
    disp: np.ndarray
    a_d: np.ndarray = field(repr=False, default=None)
    b_d: np.ndarray = field(repr=False, default=None)


def point_map(p: RigParameters) -> np.ndarray:
    """(4, 7) map from q to the vertical displacement at points 1..4 (rigid part + modal shapes)."""
    xy = p.points_xy()
    rigid = np.column_stack([np.ones(4), xy[:, 1], -xy[:, 0]])
    flex = np.array(p.flex_shape_points).T  # (4 points, 4 modes)
    return np.hstack([rigid, flex])


def exciter_map(p: RigParameters) -> np.ndarray:
    """(7,) map from q to the vertical displacement under the exciter."""
    return np.concatenate([[1.0, p.exciter_y_m, -p.exciter_x_m], p.flex_shape_exciter])


def rigid_matrices(p: RigParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass, stiffness and damping of the 3-DOF rigid body on its isolators (z, theta, gamma)."""
    t = point_map(p)[:, :3]
    m = np.diag([p.mass_kg, p.ixx_kgm2, p.iyy_kgm2])
    return m, p.isolator_k_npm * t.T @ t, p.isolator_c_nspm * t.T @ t


def build_model(p: RigParameters = RigParameters()) -> RigModel:
    """Continuous state-space of the linear rig and its exact ZOH discretisation at ``p.fs_hz``."""
    import control

    nq = 7
    m_r, k_r, c_r = rigid_matrices(p)
    w = 2 * np.pi * np.array(p.flex_freq_hz)
    mm = np.array(p.flex_modal_mass_kg)
    m_q = np.zeros((nq, nq))
    k_q = np.zeros((nq, nq))
    c_q = np.zeros((nq, nq))
    m_q[:3, :3], k_q[:3, :3], c_q[:3, :3] = m_r, k_r, c_r
    m_q[3:, 3:] = np.diag(mm)
    k_q[3:, 3:] = np.diag(mm * w**2)
    c_q[3:, 3:] = np.diag(2 * np.array(p.flex_damping) * w * mm)
    pts = point_map(p)                       # (4, 7)
    # generalised force from the 5 drive forces: exciter at its point, actuators at points 1..4
    f_map = np.column_stack([exciter_map(p), pts.T])  # (7, 5)
    m_inv = np.linalg.inv(m_q)
    tau = np.array(p.coil_tau_s)
    n = 2 * nq + 5
    a = np.zeros((n, n))
    a[:nq, nq:2 * nq] = np.eye(nq)
    a[nq:2 * nq, :nq] = -m_inv @ k_q
    a[nq:2 * nq, nq:2 * nq] = -m_inv @ c_q
    a[nq:2 * nq, 2 * nq:] = m_inv @ f_map
    a[2 * nq:, 2 * nq:] = -np.diag(1 / tau)
    b = np.zeros((n, 9))
    b[2 * nq:, :5] = np.diag(p.force_per_volt / tau)
    b[nq:2 * nq, 5:] = m_inv @ pts.T          # nonlinear isolator forces act at the corners
    # sensor volts = acceleration at points 1..4 * volts per m/s^2
    c_acc = p.sensor_volts_per_mps2 * pts @ a[nq:2 * nq, :]
    d_acc = p.sensor_volts_per_mps2 * pts @ b[nq:2 * nq, :]
    disp = np.hstack([pts, np.zeros((4, nq + 5))])
    sysd = control.c2d(control.ss(a, b, c_acc, d_acc), 1.0 / p.fs_hz, method="zoh")
    return RigModel(p, a, b, c_acc, d_acc, disp, np.asarray(sysd.A), np.asarray(sysd.B))


class RigPlant(Plant):
    """The rig emulator, batched: B independent rigs (same parameters, independent sensor noise).

    ``step(drive_v)``: drives x0..x4 (B, 5) V commanded at sample n; they act during sample n+1
    (latency); returns the sensor sample d1..d4 (B, 4) V taken at the end of sample n."""

    linear = False
    _NOISE_CHUNK = 4096

    def __init__(self, batch_size: int = 1, dtype=np.float64, params: RigParameters = RigParameters(),
                 seed: int = 0, name: str = "rig"):
        super().__init__(batch_size, dtype)
        self.name = name
        self.params = params
        self.fs_hz = params.fs_hz
        self.model = m = build_model(params)
        # one stacked matrix: [x, applied drives, isolator forces] @ g -> next state
        self._g = np.ascontiguousarray(np.vstack([m.a_d.T, m.b_d.T]), dtype=self.dtype)
        self._ct = np.ascontiguousarray(m.c_acc[:, :].T, dtype=self.dtype)
        self._dnl = np.ascontiguousarray(m.d_acc[:, 5:].T, dtype=self.dtype)
        self._dispt = np.ascontiguousarray(m.disp.T, dtype=self.dtype)
        self._kbeta = params.isolator_k_npm * params.isolator_beta_per_m2
        self._lsb = 2 * params.adc_range_v / 2**params.adc_bits
        self._n = m.a_d.shape[0]
        self._z = np.zeros((batch_size, self._n + 9), dtype=self.dtype)  # [x | applied | f_nl]
        self._pending = np.zeros((batch_size, params.latency_samples, 5), dtype=self.dtype)
        # row-block size: z (rows, 28) @ g (28, 19) stays at or below OpenBLAS's one-thread size
        self._chunk_rows = max(1, (4 * 65536) // (self._z.shape[1] * self._n))
        self.manual_seed(seed)

    def _hardening(self, w: np.ndarray) -> np.ndarray:
        """Extra isolator force (N) at displacements w (m): -k w bw2 / (1 + bw2 / h), bw2 = beta w^2."""
        bw2 = self.params.isolator_beta_per_m2 * w * w
        return -self.params.isolator_k_npm * w * bw2 / (1.0 + bw2 / self.params.isolator_hardening_max)

    def manual_seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(int(seed))
        self._noise = np.empty((0, self.batch_size, 4))
        self._noise_pos = 0

    def _next_noise(self) -> np.ndarray:
        if self._noise_pos >= len(self._noise):
            self._noise = self._rng.standard_normal((self._NOISE_CHUNK, self.batch_size, 4)) * self.params.sensor_noise_v
            self._noise_pos = 0
        self._noise_pos += 1
        return self._noise[self._noise_pos - 1]

    @property
    def state(self) -> np.ndarray:
        """(B, 19) the linear state [q, q', coil forces] (a view)."""
        return self._z[:, :self._n]

    def reset(self, mask=None) -> None:
        if mask is None:
            self._z[:] = 0
            self._pending[:] = 0
        else:
            self._z[mask] = 0
            self._pending[mask] = 0

    def step(self, drive_v: np.ndarray) -> np.ndarray:
        b = self.batch_size
        noise = self._next_noise() if self.params.sensor_noise_v > 0 else None
        if b > self._chunk_rows:  # row blocks keep each product on OpenBLAS's one-thread path
            drive_v = np.asarray(drive_v, dtype=self.dtype).reshape(b, 5)
            c = self._chunk_rows
            return np.concatenate([self._step_rows(slice(r, r + c), drive_v[r:r + c],
                                                   None if noise is None else noise[r:r + c])
                                   for r in range(0, b, c)])
        return self._step_rows(slice(None), drive_v, noise)

    def _step_rows(self, rows: slice, drive_v: np.ndarray, noise) -> np.ndarray:
        """One sample for batch rows ``rows`` (a slice); the same arithmetic, operation by operation,
        whatever the slice (the golden trajectory pins it)."""
        n, p = self._n, self.params
        z = self._z[rows]
        pending = self._pending[rows]
        drive_v = np.asarray(drive_v, dtype=self.dtype).reshape(z.shape[0], 5)
        if p.latency_samples:
            z[:, n:n + 5] = pending[:, 0]
            if p.latency_samples > 1:
                pending[:, :-1] = pending[:, 1:]
            pending[:, -1] = drive_v
        else:
            z[:, n:n + 5] = drive_v
        z[:, n + 5:] = self._hardening(z[:, :n] @ self._dispt)
        z[:, :n] = z @ self._g
        y = z[:, :n] @ self._ct + self._hardening(z[:, :n] @ self._dispt) @ self._dnl
        if noise is not None:
            y += noise
        if p.quantise:  # = np.clip(np.round(y / lsb) * lsb, -range, range - lsb), without the wrappers
            y = np.rint(y / self._lsb)
            y *= self._lsb
            np.minimum(y, p.adc_range_v - self._lsb, out=y)
            np.maximum(y, -p.adc_range_v, out=y)
        return y
