"""Hill-type muscle force bounds at zero velocity, vectorised over muscles.

These are MuJoCo's own muscle curves (`mju_muscleGain`, `mju_muscleBias`: piecewise-quadratic
active force-length curve, half-quadratic-then-linear passive curve) evaluated for all muscles
at once with their length derivatives. MuJoCo evaluates them one muscle at a time and gives no
derivative, which is why they are re-implemented here; `tests/test_model.py` checks them against
MuJoCo's functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MINVAL = 1e-15


@dataclass(frozen=True)
class MuscleParams:
    """Per-muscle constants (arrays of length n_muscles) from a MuJoCo model's muscle actuators."""

    range0: np.ndarray
    range1: np.ndarray
    f0: np.ndarray  # peak isometric force, N
    lmin: np.ndarray
    lmax: np.ndarray
    fpmax: np.ndarray
    lr0: np.ndarray  # actuator length range, m
    lr1: np.ndarray

    @classmethod
    def from_model(cls, m, actuator_ids: np.ndarray) -> "MuscleParams":
        prm = m.actuator_gainprm[actuator_ids]
        force = prm[:, 2].copy()
        scale = prm[:, 3]
        acc0 = m.actuator_acc0[actuator_ids]
        auto = force < 0
        force[auto] = scale[auto] / np.maximum(_MINVAL, acc0[auto])
        lr = m.actuator_lengthrange[actuator_ids]
        return cls(prm[:, 0].copy(), prm[:, 1].copy(), force, prm[:, 4].copy(), prm[:, 5].copy(),
                   prm[:, 7].copy(), lr[:, 0].copy(), lr[:, 1].copy())

    @property
    def optimal_length(self) -> np.ndarray:
        return (self.lr1 - self.lr0) / np.maximum(_MINVAL, self.range1 - self.range0)


def normalised_length(p: MuscleParams, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised fibre length l~ (1 = optimal) and dl~/dL (1/m)."""
    L0 = np.maximum(_MINVAL, p.optimal_length)
    return p.range0 + (length - p.lr0) / L0, 1.0 / L0


def active_length_curve(x: np.ndarray, lmin: np.ndarray, lmax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's normalised active force-length curve FL(x) and dFL/dx."""
    a = 0.5 * (lmin + 1.0)
    b = 0.5 * (1.0 + lmax)
    fl = np.zeros_like(x)
    d = np.zeros_like(x)
    inside = (x >= lmin) & (x <= lmax)
    s1 = inside & (x <= a)
    s2 = inside & (x > a) & (x <= 1.0)
    s3 = inside & (x > 1.0) & (x <= b)
    s4 = inside & (x > b)
    w1 = np.maximum(_MINVAL, a - lmin)
    w2 = np.maximum(_MINVAL, 1.0 - a)
    w3 = np.maximum(_MINVAL, b - 1.0)
    w4 = np.maximum(_MINVAL, lmax - b)
    u = (x - lmin) / w1
    fl = np.where(s1, 0.5 * u * u, fl)
    d = np.where(s1, u / w1, d)
    u = (1.0 - x) / w2
    fl = np.where(s2, 1.0 - 0.5 * u * u, fl)
    d = np.where(s2, u / w2, d)
    u = (x - 1.0) / w3
    fl = np.where(s3, 1.0 - 0.5 * u * u, fl)
    d = np.where(s3, -u / w3, d)
    u = (lmax - x) / w4
    fl = np.where(s4, 0.5 * u * u, fl)
    d = np.where(s4, -u / w4, d)
    return fl, d


def passive_length_curve(x: np.ndarray, lmax: np.ndarray, fpmax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's normalised passive force curve FP(x) (times fpmax) and its derivative."""
    b = 0.5 * (1.0 + lmax)
    w = np.maximum(_MINVAL, b - 1.0)
    u = (x - 1.0) / w
    quad = (x > 1.0) & (x <= b)
    lin = x > b
    fp = np.where(quad, fpmax * 0.5 * u * u, 0.0)
    d = np.where(quad, fpmax * u / w, 0.0)
    v = (x - b) / w
    fp = np.where(lin, fpmax * (0.5 + v), fp)
    d = np.where(lin, fpmax / w, d)
    return fp, d


def force_bounds(p: MuscleParams, length: np.ndarray):
    """Tension bounds at zero velocity (newtons, tension positive) and their length derivatives.

    f_min = F0·FP(l~) (activation 0: passive force), f_max = F0·(FL(l~) + FP(l~)) (activation 1;
    FV(0) = 1). Returns (f_min, f_max, df_min/dL, df_max/dL), derivatives in N/m.
    """
    x, dx = normalised_length(p, length)
    fl, dfl = active_length_curve(x, p.lmin, p.lmax)
    fp, dfp = passive_length_curve(x, p.lmax, p.fpmax)
    f_min = p.f0 * fp
    f_max = p.f0 * (fl + fp)
    return f_min, f_max, p.f0 * dfp * dx, p.f0 * (dfl + dfp) * dx
