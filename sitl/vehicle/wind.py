"""Wind: a steady mean plus Dryden turbulence, MIL-F-8785C's low-altitude form (below 1000 ft).

MIL-F-8785C (1980), section 3.7, with h the height in feet and W20 the wind speed at 20 ft:

    L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h)^1.2                     scale lengths, ft
    sigma_w = 0.1 W20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4   intensities
    W20: light 15 kt, moderate 30 kt, severe 45 kt

and the Dryden spectra (one-sided, in spatial frequency Omega, rad/m):

    Phi_u(Omega) = sigma_u^2 (2 L_u / pi) / (1 + (L_u Omega)^2)
    Phi_v(Omega) = sigma_v^2 (L_v / pi) (1 + 3 (L_v Omega)^2) / (1 + (L_v Omega)^2)^2   (w alike)

Taylor's frozen field moves past the vehicle at its airspeed V (held at 1 m/s or more: a hovering
vehicle in calm air still meets the eddies the gusts carry), so in time, with T = L / V, the gusts are
white noise through H_u(s) = sigma_u sqrt(2 T) / (1 + T s) and H_v(s) = sigma_v sqrt(T) (1 + sqrt(3) T s)
/ (1 + T s)^2. Each is discretised exactly for a step of the simulator (the noise's covariance over
the step is integrated in closed form), so the sampled process has the continuous one's statistics
at any rate. u is along the mean wind (east in calm air), v across it, w up. The height is held at
10 ft or more, where MIL-F-8785C's low-altitude form starts.
"""

from __future__ import annotations

import math

import numpy as np

from sitl.vehicle.normals import Normals

FT = 0.3048
KNOT = 0.514444
W20_M_S = {"none": 0.0, "light": 15 * KNOT, "moderate": 30 * KNOT, "severe": 45 * KNOT}
TURBULENCE = tuple(W20_M_S)
MIN_HEIGHT_M = 10 * FT
MIN_AIRSPEED_M_S = 1.0
SQRT3 = math.sqrt(3.0)


def scales(height_m: float, w20_m_s: float) -> tuple[float, float, float, float]:
    """(L_u = L_v, L_w in m; sigma_u = sigma_v, sigma_w in m/s) at a height, MIL-F-8785C low altitude."""
    h = max(height_m, MIN_HEIGHT_M) / FT
    d = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20_m_s
    return h / d ** 1.2 * FT, h * FT, sigma_w / d ** 0.4, sigma_w


def psd_u(omega, sigma: float, length: float, airspeed: float):
    """The longitudinal spectrum in time: one-sided, (m/s)^2 per rad/s, Phi_u(omega / V) / V."""
    x = length * np.asarray(omega) / airspeed
    return sigma ** 2 * 2 * length / (math.pi * airspeed) / (1 + x ** 2)


def psd_vw(omega, sigma: float, length: float, airspeed: float):
    """The lateral and vertical spectrum in time, as psd_u."""
    x = length * np.asarray(omega) / airspeed
    return sigma ** 2 * length / (math.pi * airspeed) * (1 + 3 * x ** 2) / (1 + x ** 2) ** 2


def _second_order(T: float, dt: float) -> tuple[float, float, float, float, float, float]:
    """Exact discretisation of x1' = (n - x1)/T, x2' = (x1 - x2)/T for unit white noise n over dt:
    (a, c) of the transition [[a, 0], [c, a]] and (l11, l21, l22) of the Cholesky factor of the
    step's noise covariance Q = int_0^dt g g^T ds, g(s) = e^{A s} B = [e^{-s/T}, (s/T) e^{-s/T}] / T."""
    a = math.exp(-dt / T)
    b = 2.0 / T
    e = math.exp(-b * dt)
    i0 = (1 - e) / b
    i1 = (1 - e * (1 + b * dt)) / b ** 2
    i2 = (2 - e * (2 + 2 * b * dt + (b * dt) ** 2)) / b ** 3
    q11, q21, q22 = i0 / T ** 2, i1 / T ** 3, i2 / T ** 4
    l11 = math.sqrt(q11)
    l21 = q21 / l11
    return a, dt / T * a, l11, l21, math.sqrt(max(q22 - l21 * l21, 0.0))


class Wind:
    """Mean wind (ENU m/s) plus Dryden gusts of a turbulence level, from its own random generator."""

    def __init__(self, mean=(0.0, 0.0, 0.0), turbulence: str = "none", rng: np.random.Generator | None = None,
                 dt: float = 0.0025):
        if turbulence not in W20_M_S:
            raise ValueError(f"turbulence must be one of {TURBULENCE}, not {turbulence!r}")
        self.mean = np.asarray(mean, dtype=float).reshape(3)
        self.turbulence, self.w20 = turbulence, W20_M_S[turbulence]
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._normals = Normals(self.rng)
        self.dt = float(dt)
        self._u = 0.0
        self._v = [0.0, 0.0]
        self._w = [0.0, 0.0]
        self._key = None  # (height, airspeed) the coefficients below are for
        self._coefficients = None
        self.mean_floats = tuple(self.mean.tolist())  # the per-step arithmetic is on floats
        horizontal = math.hypot(self.mean[0], self.mean[1])
        self._along = tuple((self.mean[:2] / horizontal).tolist()) if horizontal > 0 else (1.0, 0.0)
        self.gust = (0.0, 0.0, 0.0)  # the turbulence part of the last sample, in (u, v, w)

    def step(self, height_m: float, airspeed_m_s: float) -> tuple[float, float, float]:
        """Advance one dt at the vehicle's height and airspeed; the wind (ENU m/s) over the next step."""
        if self.w20 == 0.0:
            return self.mean_floats
        V = max(airspeed_m_s, MIN_AIRSPEED_M_S)
        if self._key != (height_m, V):
            lu, lw, su, sw = scales(height_m, self.w20)
            self._key = (height_m, V)
            self._coefficients = (math.exp(-self.dt * V / lu), su,
                                  [(sigma * math.sqrt(length / V), _second_order(length / V, self.dt))
                                   for length, sigma in ((lu, su), (lw, sw))])
        a, su, filters = self._coefficients
        n = self._normals.take(5)
        self._u = a * self._u + su * math.sqrt(1 - a * a) * n[0]
        out = [self._u]
        for state, (gain, (p, c, l11, l21, l22)), n1, n2 in zip((self._v, self._w), filters, n[1::2], n[2::2]):
            x1, x2 = state
            state[0] = p * x1 + l11 * n1
            state[1] = c * x1 + p * x2 + l21 * n1 + l22 * n2
            out.append(gain * (SQRT3 * state[0] + (1 - SQRT3) * state[1]))
        self.gust = tuple(out)
        ex, ey = self._along
        mx, my, mz = self.mean_floats
        return mx + ex * out[0] - ey * out[1], my + ey * out[0] + ex * out[1], mz + out[2]
