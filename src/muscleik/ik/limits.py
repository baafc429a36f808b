"""Limits: inequality rows of one step (joint range, trust region, floor, balance, force bounds).

Each limit carries its level and says its rows; `residual_at(conf)` is how far the real
(nonlinear) model is outside the limit at a configuration, in the limit's unit.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from muscleik.ik.config import FLOOR_SLACK, LOADED_FORCE, ZERO_WEIGHT, Level
from muscleik.ik.configuration import Configuration, StepContext
from muscleik.ik.rows import Rows
from muscleik.model import GRAVITY, Model, State


def joint_range(model: Model, on: bool) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of every independent coordinate (rad or m) from the model file's joint
    ranges; ±inf for the root and unlimited joints, or for all when `on` is False. The model
    itself is not changed (several IKs may share it)."""
    lo = np.full(model.n, -np.inf)
    hi = np.full(model.n, np.inf)
    if on:
        for k, j in enumerate(model.joint_ids):
            if model.m.jnt_limited[j]:
                lo[model.n_root + k], hi[model.n_root + k] = model.m.jnt_range[j]
    return lo, hi


@functools.lru_cache(maxsize=None)
def _identity(n: int) -> np.ndarray:
    """The n × n identity, read-only (the G of simple bounds, the same at every step)."""
    eye = np.eye(n)
    eye.setflags(write=False)
    return eye


@dataclass(frozen=True)
class JointLimitsAndTrustRegion:
    """θ_min ≤ θ + Δθ ≤ θ_max and |Δθ| ≤ `max_joint_step` (a posture already past a limit may
    stay where it is): the solver's simple bounds."""

    lower: np.ndarray
    upper: np.ndarray
    level: Level = Level.HARD
    name: str = "joint limits and trust region"
    unit: str = "rad"

    def rows(self, ctx: StepContext) -> Rows:
        model, step = ctx.model, ctx.config.max_joint_step
        nr = model.n_root
        lo, hi = np.empty(model.n), np.empty(model.n)
        lo[:nr], hi[:nr] = -step, step
        qj = ctx.q[model.nq_root:]
        np.subtract(self.lower[nr:], qj, out=lo[nr:])
        np.subtract(self.upper[nr:], qj, out=hi[nr:])
        np.minimum(np.maximum(lo[nr:], -step, out=lo[nr:]), 0.0, out=lo[nr:])
        np.maximum(np.minimum(hi[nr:], step, out=hi[nr:]), 0.0, out=hi[nr:])
        return Rows(self.level, self.name, _identity(model.n), lo, hi, "rad", simple=True)

    def residual_at(self, conf: Configuration) -> float:
        m = conf.model
        qj = conf.q[m.nq_root:]
        j = slice(m.n_root, None)
        return float(max(0.0, (self.lower[j] - qj).max(initial=0.0), (qj - self.upper[j]).max(initial=0.0)))


def heel_points(model: Model) -> np.ndarray:
    """(k,) bool: which contact points are heel points."""
    return np.array([c.kind == "heel" for c in model.contacts], bool)


def _floor(ctx_model: Model, config) -> np.ndarray:
    """Lowest allowed height (m) of every foot point: 0, or −pad for heels on a spring pad."""
    floor = np.zeros(len(ctx_model.contacts))
    if config.heel_spring > 0:
        floor[heel_points(ctx_model)] = -config.heel_pad
    return floor


@dataclass(frozen=True)
class Floor:
    """Every foot point stays on or above the floor: z + J_z Δθ ≥ floor.

    `points`: the points with rows (default all). The IK gives rows to the points not on a
    segment whose pose is a task (the heels): rows repeating what the feet poses already fix
    make the active set degenerate, which dual active-set solvers handle badly.
    """

    points: np.ndarray | None = None  # bool (k,)
    level: Level = Level.HARD
    name: str = "floor"
    unit: str = "m"

    def rows(self, ctx: StepContext) -> Rows:
        sel = slice(None) if self.points is None else self.points
        z = ctx.st.contact_pos[sel, 2]
        lo = -(np.maximum(z - _floor(ctx.model, ctx.config)[sel], 0.0) + FLOOR_SLACK)
        return Rows(self.level, self.name, ctx.st.J_contact[sel, 2, :], lo, np.full(len(z), np.inf), "m")

    def residual_at(self, conf: Configuration) -> float:
        z = conf.state.contact_pos[:, 2]
        return float(max(0.0, (_floor(conf.model, conf.config) - z).max()))


@dataclass(frozen=True)
class LoadedHeelsStay:
    """Contact complementarity within a step: a heel point that carries force in the current
    statics (normal force > `LOADED_FORCE`) cannot leave the floor in this step; it may rise
    once the statics no longer loads it. Option `contact_complementarity`."""

    heels: np.ndarray  # (k,) bool: the heel points (`heel_points`)
    level: Level = Level.CONTACT
    name: str = "loaded heels stay"
    unit: str = "m"

    def rows(self, ctx: StepContext) -> Rows:
        n = ctx.model.n
        if ctx.statics is None or not ctx.statics.feasible:
            return Rows.empty(self.level, self.name, n, "m")
        loaded = self.heels & (ctx.statics.contact_forces[:, 2] > LOADED_FORCE)
        k = int(loaded.sum())
        # No higher than now, and back down to a fifth of the contact band when it has climbed above
        # that: held only at "no higher", a heel climbs by the steps' curvature (≈ 1 mm per
        # 0.1 rad step near standing) until it leaves the band, the support polygon shrinks to
        # the toes and balance tips the body forward onto them.
        z = ctx.st.contact_pos[loaded, 2]
        hold = 0.2 * ctx.config.contact_tol
        return Rows(self.level, self.name, ctx.st.J_contact[loaded, 2, :], np.full(k, -np.inf),
                    FLOOR_SLACK + np.minimum(0.0, hold - z), "m")

    def residual_at(self, conf: Configuration) -> float:
        return 0.0  # a condition on the step, not on a posture


def support_edges(pts: np.ndarray) -> np.ndarray | None:
    """(e, 3) edges [n_x, n_y, offset] of the convex hull of 2-D points (outward unit normal n,
    n·p + offset ≤ 0 inside, counter-clockwise), or None when the points span no area (fewer
    than three, or all on a line).

    Andrew's monotone chain, written out because the foot has about a dozen points: scipy's
    Qhull (`ConvexHull`, the tests' oracle) spends longer setting up than the whole hull takes
    here, once per IK step. Collinear and repeated points are dropped, as Qhull merges them."""
    P = sorted(map(tuple, np.asarray(pts, float).tolist()))

    def chain(seq):
        out: list = []
        for x, y in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (y - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (x - out[-2][0])) <= 0.0:
                out.pop()
            out.append((x, y))
        return out

    V = chain(P)[:-1] + chain(reversed(P))[:-1]
    if len(V) < 3:
        return None
    out = []
    for (x0, y0), (x1, y1) in zip(V, V[1:] + V[:1]):
        nx, ny = y1 - y0, x0 - x1
        r = math.hypot(nx, ny)
        nx, ny = nx / r, ny / r
        out.append((nx, ny, -(nx * x0 + ny * y0)))
    return np.array(out)


def com_outside(st: State, mask: np.ndarray) -> float:
    """How far (m) the COM's ground projection lies outside the hull of the points in `mask`
    (0 inside; 1 m when fewer than three points, or points all on a line, carry the body)."""
    eq = support_edges(st.contact_pos[mask, :2]) if mask.sum() >= 3 else None
    if eq is None:
        return 1.0
    return max(0.0, float((eq[:, :2] @ st.com[:2] + eq[:, 2]).max()))


def _depth_inside(st: State, mask: np.ndarray) -> float:
    """How far (m) the COM's ground projection lies inside the hull of the points in `mask`
    (negative outside; −1 m with fewer than three points)."""
    eq = support_edges(st.contact_pos[mask, :2]) if mask.sum() >= 3 else None
    if eq is None:
        return -1.0
    return -float((eq[:, :2] @ st.com[:2] + eq[:, 2]).max())


@dataclass(frozen=True)
class SupportPolygon:
    """Ground projection of the COM inside the convex hull of the points in contact, with
    `polygon_margin` (eq. 24). Static balance only."""

    heels: np.ndarray  # (k,) bool: the heel points (`heel_points`)
    level: Level = Level.BALANCE
    name: str = "COM over the support polygon"
    unit: str = "m"

    def rows(self, ctx: StepContext) -> Rows:
        st, mask = ctx.st, ctx.mask
        pts = st.contact_pos[mask, :2]
        eq = support_edges(pts) if len(pts) >= 3 else None
        if eq is None:
            return Rows.empty(self.level, self.name, ctx.model.n, "m")
        nrm, off = eq[:, :2], eq[:, 2]  # n·p + off ≤ 0 inside
        hi = -off - nrm @ st.com[:2] - ctx.config.polygon_margin
        G = nrm @ st.J_com[:2]
        # The polygon is that of the contacts at the start of the step: a heel that leaves the
        # floor in the step shrinks it, and the next steps bring the COM over the rest (this
        # level has priority over the pelvis). Forbidding the heel to leave until the COM is over
        # the other contacts was tried: in the squat the pelvis target then pins the COM behind
        # the toes, one heel stays down at its ankle limit and the squat stalls.
        return Rows(self.level, self.name, G, np.full(len(hi), -np.inf), hi, "m")

    def residual_at(self, conf: Configuration) -> float:
        return com_outside(conf.state, conf.contact_mask)


def _force_rows(dfdq: np.ndarray, dbound_dL: np.ndarray, B: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """∂(f − f_bound)/∂θ of the muscles `rows` (indices): the bound moves with the muscle's
    length, ∂f_bound/∂θ = (∂f_bound/∂L)(∂L/∂θ) = −(∂f_bound/∂L) Bᵀ."""
    G = np.multiply(dbound_dL[:, None], B.T)
    G += dfdq
    return G.take(rows, axis=0)


@dataclass(frozen=True)
class MuscleCapacity:
    """f(θ+Δθ) ≤ f_max(θ+Δθ), linearised (the paper's upper force-bound rows); rows scaled to
    fractions of each muscle's maximum isometric force. `residual_at`: where the statics has no
    solution, the largest shortfall (N or N·m) of a coordinate the muscles cannot hold."""

    level: Level = Level.FORCES
    name: str = "muscle capacity"
    unit: str = "N"

    def rows(self, ctx: StepContext) -> Rows:
        if ctx.dfdq is None or ctx.statics is None:
            return Rows.empty(self.level, self.name, ctx.model.n, "N")
        st, f, res = ctx.st, ctx.statics.forces, ctx.statics
        # A muscle held at its bound moves with that bound (its ∂f/∂θ is the bound's, by the
        # active-set sensitivity): its row would be 0·Δθ ≤ 0 up to rounding, so it is left out.
        up = np.flatnonzero(~res.active_upper)
        G = _force_rows(ctx.dfdq, st.df_max_dL, st.B, up)
        hi = st.f_max - f
        np.maximum(hi, 0.0, out=hi)
        return Rows(self.level, self.name, G, np.full(len(up), -np.inf), hi.take(up), "N",
                    scale=1.0 / ctx.model.muscle.f0.take(up))

    def residual_at(self, conf: Configuration) -> float:
        res = conf.statics_result()
        if res.feasible:
            return 0.0
        return max((abs(v) for _, v in res.infeasible_dofs), default=0.0)


@dataclass(frozen=True)
class PassiveFloor:
    """f(θ+Δθ) ≥ f_min(θ+Δθ), linearised (the lower force-bound rows), as fractions of max force."""

    level: Level = Level.PASSIVE
    name: str = "muscle passive floor"
    unit: str = "N"

    def rows(self, ctx: StepContext) -> Rows:
        if ctx.dfdq is None or ctx.statics is None:
            return Rows.empty(self.level, self.name, ctx.model.n, "N")
        st, f, res = ctx.st, ctx.statics.forces, ctx.statics
        free = np.flatnonzero(~res.active_lower)
        G = _force_rows(ctx.dfdq, st.df_min_dL, st.B, free)
        lo = f - st.f_min
        np.negative(np.maximum(lo, 0.0, out=lo), out=lo)
        return Rows(self.level, self.name, G, lo.take(free), np.full(len(free), np.inf), "N",
                    scale=1.0 / ctx.model.muscle.f0.take(free))

    def residual_at(self, conf: Configuration) -> float:
        return 0.0  # met by the statics at every posture where it has a solution


@dataclass(frozen=True)
class GroundPushes:
    """The ground can only push: contact pyramid weights β + ∂β/∂θ Δθ ≥ 0 (the contact-force
    counterpart of the muscle rows), scaled by the body weight. Keeps a step from leading into a
    posture whose statics needs the floor to pull."""

    heels: np.ndarray  # (k,) bool: the heel points (`heel_points`)
    level: Level = Level.FORCES
    name: str = "ground pushes only"
    unit: str = "N"

    def rows(self, ctx: StepContext) -> Rows:
        if ctx.dxdq is None or ctx.statics is None or ctx.statics.ground != "contact":
            return Rows.empty(self.level, self.name, ctx.model.n, "N")
        nm = len(ctx.model.muscle_names)
        pts = ctx.statics.contact_mask.copy()
        if ctx.config.heel_spring > 0:  # spring heels are not force unknowns
            pts &= ~self.heels
        nb = 4 * int(pts.sum())  # the pyramid weights follow the muscles; any other unknowns after them
        beta = ctx.statics.x[nm:nm + nb]
        dbeta = ctx.dxdq[nm:nm + nb]
        free = beta > ZERO_WEIGHT  # a weight at zero moves with its bound (0): its row is 0·Δθ ≥ 0
        lo = -beta[free]
        return Rows(self.level, self.name, dbeta[free], lo, np.full(len(lo), np.inf), "N",
                    scale=1.0 / (ctx.st.total_mass * GRAVITY))

    def residual_at(self, conf: Configuration) -> float:
        return 0.0
