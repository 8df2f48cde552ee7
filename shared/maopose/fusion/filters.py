"""One Euro filter (Casiez et al., CHI 2012) over whole arrays of joints at once.

Written here because filterpy has Kalman filters but no One Euro, and the published one-euro
packages filter one scalar per object; this one filters (P, J, 3) in one step.
"""

import numpy as np


def _alpha(cutoff_hz, dt):
    tau = 1.0 / (2 * np.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt)


class OneEuroFilter:
    def __init__(self, min_cutoff_hz=1.5, beta=0.3, d_cutoff_hz=1.0):
        self.min_cutoff_hz, self.beta, self.d_cutoff_hz = min_cutoff_hz, beta, d_cutoff_hz
        self.x = None
        self.dx = None

    def keep(self, rows):
        """Keep the state of these entries along the first axis (tracks that stay), in this order."""
        if self.x is not None:
            self.x, self.dx = self.x[rows], self.dx[rows]

    def __call__(self, x, dt):
        """Filter x (any shape); NaN entries neither update nor disturb the state, and come back NaN.
        An entry seen for the first time (or again after NaN) starts from its value."""
        x = np.asarray(x, dtype=float)
        if self.x is None or self.x.shape[1:] != x.shape[1:]:
            self.x, self.dx = np.full(x.shape, np.nan), np.zeros(x.shape)
        elif len(self.x) != len(x):  # people (tracks) came or went: keep the state of those that stay
            n = min(len(x), len(self.x))
            grown_x, grown_dx = np.full(x.shape, np.nan), np.zeros(x.shape)
            grown_x[:n], grown_dx[:n] = self.x[:n], self.dx[:n]
            self.x, self.dx = grown_x, grown_dx
        fresh = np.isnan(self.x)
        dx = np.where(fresh, 0.0, (x - self.x) / dt)
        a_d = _alpha(self.d_cutoff_hz, dt)
        dx_hat = np.where(np.isfinite(dx), a_d * dx + (1 - a_d) * self.dx, self.dx)
        speed = np.linalg.norm(dx_hat, axis=-1, keepdims=True)  # one cutoff per 3D point
        a = _alpha(self.min_cutoff_hz + self.beta * speed, dt)
        out = np.where(fresh, x, a * x + (1 - a) * self.x)
        seen = np.isfinite(x)
        self.x = np.where(seen, out, np.nan)  # a gap restarts the entry
        self.dx = np.where(seen, dx_hat, 0.0)
        return np.where(seen, out, np.nan)
