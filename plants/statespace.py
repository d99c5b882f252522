"""A batched discrete-time linear state-space plant (used by ``ode`` and ``ode-corrected``).

Convention (as the rig): the drives u(n) are held over sample n; the returned sensor sample is taken
at its end: x(n+1) = A x(n) + B u(n), y(n) = C x(n+1) + D u(n)."""
from __future__ import annotations

import numpy as np

from plants.base import Plant


class StateSpacePlant(Plant):
    """B copies of one discrete system (A, B, C, D); inputs (B, 5) V, outputs (B, 4) V."""

    def __init__(self, a, b, c, d, batch_size: int = 1, dtype=np.float64, name: str = "ss",
                 fs_hz: float = 1000.0):
        super().__init__(batch_size, dtype)
        self.name = name
        self.fs_hz = float(fs_hz)
        self.a, self.b, self.c, self.d = (np.asarray(m, dtype=np.float64) for m in (a, b, c, d))
        if self.b.shape[1] != self.n_inputs or self.c.shape[0] != self.n_outputs:
            raise ValueError(f"state-space plant must be 5-in/4-out, got B {self.b.shape}, C {self.c.shape}")
        self._at, self._bt, self._ct, self._dt = (np.ascontiguousarray(m.T, dtype=self.dtype)
                                                  for m in (self.a, self.b, self.c, self.d))
        self._x = np.zeros((self.batch_size, self.a.shape[0]), dtype=self.dtype)

    @property
    def state(self) -> np.ndarray:
        """(B, n) the current state x(n) (a view)."""
        return self._x

    def reset(self, mask=None) -> None:
        if mask is None:
            self._x[:] = 0
        else:
            self._x[np.asarray(mask)] = 0

    def step(self, drive_v):
        u = np.asarray(drive_v, dtype=self.dtype).reshape(self.batch_size, self.n_inputs)
        self._x = self._x @ self._at + u @ self._bt
        return self._x @ self._ct + u @ self._dt

    def frequency_response(self, freqs_hz) -> np.ndarray:
        """Complex response (4, 5, F) at ``freqs_hz``, for the end-of-sample output convention."""
        f = np.atleast_1d(np.asarray(freqs_hz, dtype=np.float64))
        out = np.empty((self.n_outputs, self.n_inputs, len(f)), dtype=complex)
        eye = np.eye(self.a.shape[0])
        for k, fk in enumerate(f):
            z = np.exp(2j * np.pi * fk / self.fs_hz)
            # y = C x(n+1) + D u(n): X(n+1) = z X(n) -> C z (zI - A)^-1 B + D
            out[:, :, k] = self.c @ np.linalg.solve(z * eye - self.a, self.b) * z + self.d
        return out
