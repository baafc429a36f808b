"""Minimum muscle-force-change inverse kinematics (the paper's eq. 20-24), and its baselines.

One step solves a QP for Δθ over the independent coordinates:

    minimise   Δθᵀ (W ∂f/∂θ)ᵀ (W ∂f/∂θ) Δθ + ε‖Δθ‖²          criterion `muscle`
               ‖Δθ‖²                                         criterion `min_norm` (eq. 12)
               Δθᵀ M(θ) Δθ  (joint-space inertia)           criterion `weighted` (eq. 11)
    s.t.       J_task Δθ = Δx                 pelvis position (all axes or height), orientation
               J_toes Δθ = −drift             toes fixed in position and orientation
               z_heel + J_z Δθ ≥ 0            heels free to rise, never below the floor
               f + ∂f/∂θ Δθ ≤ f_max + ∂f_max/∂θ Δθ  (and ≥ f_min + …)   muscle bounds at θ+Δθ
               A_poly (c + J_com Δθ) ≤ b_poly  COM ground projection in the support polygon (eq. 24)
               θ_min ≤ θ + Δθ ≤ θ_max, |Δθ| ≤ trust region.

Tasks, constraints and criteria are small objects (mink-style) stacked by `solve_step`; adding a
task never touches the solver. W = I (`newton`, the paper's literal Σ(Δf)²) or diag(1/F0)
(`normalised`). No rule about heels appears anywhere: whether they rise comes from the objective
and the constraints.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Iterable, Sequence

import daqp
import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from muscleik.model import SIDES, Model, State
from muscleik.statics import CONTACT_TOL, Statics, StaticsResult
from muscleik.targets import SolveResult, Targets

CRITERIA = ("muscle", "min_norm", "weighted")
_EQ = 5


@dataclass(frozen=True)
class IKConfig:
    """Formulation switches (all recorded in experiment summaries)."""

    criterion: str = "muscle"
    ground: str = "contact"
    weight: str = "newton"  # "newton" (the paper's Σ(Δf)² in N) | "normalised" (by max force)
    pelvis: str = "xyz"  # "xyz" | "height"
    pelvis_orientation: str = "free"  # "free" | "fixed"
    joint_limits: bool = True
    lower_rows: str = "hard"  # "hard" | "off": the f ≥ f_min rows
    damping: float = 1e-6
    max_pelvis_step: float = 0.01  # m per IK step
    max_joint_step: float = 0.1  # rad per IK step
    polygon_margin: float = 0.005  # m inside the support polygon
    contact_tol: float = CONTACT_TOL
    heel_pad: float = 0.0  # m; > 0: compliant heel pad in the contact statics (see Statics)
    heel_spring: float = 0.0  # N/m; > 0 (with heel_pad): the pad is a preloaded spring (see Statics)
    contact_complementarity: bool = True  # loaded foot points cannot lift within a step
    # Recompute ∂f/∂θ every N steps only (1 = every step). The control loop uses > 1: at a high
    # rate the posture moves little per tick and ∂f/∂θ is most of a step's cost.
    sensitivity_every: int = 1

    def __post_init__(self):
        checks = {"criterion": CRITERIA, "ground": ("contact", "prescribed"), "weight": ("newton", "normalised"),
                  "pelvis": ("xyz", "height"), "pelvis_orientation": ("free", "fixed"), "lower_rows": ("hard", "off")}
        for k, allowed in checks.items():
            if getattr(self, k) not in allowed:
                raise ValueError(f"IK option {k}={getattr(self, k)!r}: choose one of {', '.join(allowed)}")


@dataclass
class StepContext:
    """What tasks and constraints see at the current posture."""

    model: Model
    config: IKConfig
    q: np.ndarray
    st: State
    mask: np.ndarray
    statics: StaticsResult | None
    dfdq: np.ndarray | None  # (m, n)
    dxdq: np.ndarray | None = None  # (m + 4·contacts, n): all statics unknowns


# ---------------------------------------------------------------------- tasks (equalities)
@dataclass
class PelvisPosition:
    target: np.ndarray  # world (3,), NaN = free axis
    axes: tuple[int, ...] = (0, 1, 2)
    name: str = "pelvis position"

    def rows(self, ctx: StepContext):
        J = ctx.st.J_body["pelvis"][:3]
        err = self.target - ctx.st.body_pos["pelvis"]
        axes = [a for a in self.axes if np.isfinite(self.target[a])]
        e = err[axes]
        nrm = np.linalg.norm(e)
        if nrm > ctx.config.max_pelvis_step:
            e = e * (ctx.config.max_pelvis_step / nrm)
        return J[axes], e

    def error(self, st: State) -> float:
        err = self.target - st.body_pos["pelvis"]
        axes = [a for a in self.axes if np.isfinite(self.target[a])]
        return float(np.linalg.norm(err[axes])) if axes else 0.0


def _rot_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World-frame rotation vector ω with exp(ω) R = R_target."""
    qt, qc = np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(qt, R_target.reshape(-1))
    mujoco.mju_mat2Quat(qc, R.reshape(-1))
    conj = np.zeros(4)
    mujoco.mju_negQuat(conj, qc)
    qe = np.zeros(4)
    mujoco.mju_mulQuat(qe, qt, conj)
    w = np.zeros(3)
    mujoco.mju_quat2Vel(w, qe, 1.0)
    return w


@dataclass
class BodyOrientation:
    body: str
    target: np.ndarray  # (3,3)
    name: str = "orientation"

    def rows(self, ctx: StepContext):
        e = _rot_error(self.target, ctx.st.body_mat[self.body])
        if np.linalg.norm(e) > ctx.config.max_joint_step:
            e = e * (ctx.config.max_joint_step / np.linalg.norm(e))
        return ctx.st.J_body[self.body][3:], e

    def error(self, st: State) -> float:
        return float(np.linalg.norm(_rot_error(self.target, st.body_mat[self.body])))


@dataclass
class BodyFixed:
    """A segment held at its pose (used for the toes: position and orientation)."""

    body: str
    pos: np.ndarray
    mat: np.ndarray
    name: str = "toes fixed"

    def rows(self, ctx: StepContext):
        st = ctx.st
        ep = self.pos - st.body_pos[self.body]
        er = _rot_error(self.mat, st.body_mat[self.body])
        step = ctx.config.max_pelvis_step
        if np.linalg.norm(ep) > step:  # a moving foot target is approached in trust-region steps
            ep = ep * (step / np.linalg.norm(ep))
        if np.linalg.norm(er) > ctx.config.max_joint_step:
            er = er * (ctx.config.max_joint_step / np.linalg.norm(er))
        return st.J_body[self.body], np.concatenate([ep, er])

    def error(self, st: State) -> float:
        return float(np.linalg.norm(self.pos - st.body_pos[self.body]))

    def rotation_error(self, st: State) -> float:
        return float(np.linalg.norm(_rot_error(self.mat, st.body_mat[self.body])))


@dataclass
class SegmentPosition:
    """A segment's origin moved toward a target position (orientation free).

    Soft: a weighted least-squares term, not an equality, because such targets (e.g. a heel
    marker in retargeting) are often redundant with the hard ones and must not make the step
    infeasible.
    """

    body: str
    pos: np.ndarray
    name: str = "segment position"
    soft: bool = True

    def rows(self, ctx: StepContext):
        e = self.pos - ctx.st.body_pos[self.body]
        if np.linalg.norm(e) > ctx.config.max_pelvis_step:
            e = e * (ctx.config.max_pelvis_step / np.linalg.norm(e))
        return ctx.st.J_body[self.body][:3], e

    def error(self, st: State) -> float:
        return float(np.linalg.norm(self.pos - st.body_pos[self.body]))


# ---------------------------------------------------------------------- constraints (G Δθ ≤ h)
class FloorContact:
    """Every foot point stays on or above the floor: z + J_z Δθ ≥ 0 (a heel on a spring pad may
    sink into the pad by up to its thickness: z ≥ −pad)."""

    name = "floor"

    def rows(self, ctx: StepContext):
        z = ctx.st.contact_pos[:, 2]
        floor = np.zeros_like(z)
        if ctx.config.heel_spring > 0:
            heel = np.array([c.kind == "heel" for c in ctx.model.contacts])
            floor[heel] = -ctx.config.heel_pad
        # 0.1 µm of slack: the toes points also sit in the toes-fixed equalities, and rounding in
        # their drift correction must not make the two contradict each other.
        return -ctx.st.J_contact[:, 2, :], np.maximum(z - floor, 0.0) + 1e-7


class LoadedContactsStay:
    """Contact complementarity within a step: a foot point that carries force in the current
    statics (normal force > `min_force`) cannot leave the floor in this step (z + J_z Δθ ≤ z);
    it may rise only once the statics no longer loads it. Option `contact_complementarity`."""

    name = "loaded contacts stay"

    def __init__(self, min_force: float = 1.0):
        self.min_force = min_force

    def rows(self, ctx: StepContext):
        if ctx.statics is None or not ctx.statics.feasible:
            return np.zeros((0, ctx.model.n)), np.zeros(0)
        # Heel points only: the toes' points sit on the toes segment, which the tasks place.
        heel = np.array([c.kind == "heel" for c in ctx.model.contacts])
        loaded = heel & (ctx.statics.contact_forces[:, 2] > self.min_force)
        return ctx.st.J_contact[loaded, 2, :], np.zeros(int(loaded.sum())) + 1e-7


def _outside_polygon(st: State, mask: np.ndarray) -> float:
    """How far (m) the COM's ground projection lies outside the hull of the points in `mask`
    (0 inside; 1 m when fewer than three points carry the body)."""
    pts = st.contact_pos[mask, :2]
    if len(pts) < 3:
        return 1.0
    hull = ConvexHull(pts)
    return max(0.0, float((hull.equations[:, :2] @ st.com[:2] + hull.equations[:, 2]).max()))


class SupportPolygon:
    """Ground projection of the COM inside the convex hull of the points in contact (eq. 24).

    `near` (m): count every point within this height as support instead of the contact set.
    The last-resort plan uses it: a heel a few millimetres up can be back on the floor within the
    step, and the polygon of the current contacts alone would then throw the COM forward.
    """

    name = "support polygon"

    def __init__(self, near: float | None = None):
        self.near = near

    def rows(self, ctx: StepContext):
        mask = ctx.mask if self.near is None else ctx.st.contact_pos[:, 2] <= self.near
        pts = ctx.st.contact_pos[mask, :2]
        if len(pts) < 3:
            return np.zeros((0, ctx.model.n)), np.zeros(0)
        hull = ConvexHull(pts)
        nrm, off = hull.equations[:, :2], hull.equations[:, 2]  # n·p + off ≤ 0 inside
        c = ctx.st.com[:2]
        Jc = ctx.st.J_com[:2]
        return nrm @ Jc, -off - nrm @ c - ctx.config.polygon_margin


class MuscleBounds:
    """f(θ+Δθ) within [f_min, f_max](θ+Δθ), linearised: the paper's force-bound rows."""

    name = "muscle force bounds"

    def __init__(self, lower: bool = True):
        self.lower = lower
        self.n_upper_rows = 0

    def rows(self, ctx: StepContext):
        if ctx.dfdq is None or ctx.statics is None:
            return np.zeros((0, ctx.model.n)), np.zeros(0)
        st, f, df, res = ctx.st, ctx.statics.forces, ctx.dfdq, ctx.statics
        dmax = st.df_max_dL[:, None] * (-st.B.T)
        dmin = st.df_min_dL[:, None] * (-st.B.T)
        # A muscle held at a bound moves with that bound (its ∂f/∂θ is the bound's, by the
        # active-set sensitivity): its row would be 0·Δθ ≤ 0 up to rounding, so it is left out.
        up = ~res.active_upper
        G = [(df - dmax)[up]]
        h = [np.maximum(st.f_max - f, 0.0)[up]]
        self.n_upper_rows = int(up.sum())
        if self.lower:
            lo = ~res.active_lower
            G.append((dmin - df)[lo])
            h.append(np.maximum(f - st.f_min, 0.0)[lo])
        return np.vstack(G), np.concatenate(h)


class ContactForceBounds:
    """The ground can only push: contact pyramid weights β + ∂β/∂θ Δθ ≥ 0 (the contact-force
    counterpart of the muscle rows). Keeps a step from leading into a posture whose statics has
    no solution, e.g. a heel pressed so deep into its pad that it would lift the body."""

    name = "contact force bounds"

    def rows(self, ctx: StepContext):
        if ctx.dxdq is None or ctx.statics is None or ctx.statics.ground != "contact":
            return np.zeros((0, ctx.model.n)), np.zeros(0)
        nm = len(ctx.model.muscle_names)
        beta = ctx.statics.x[nm:]
        dbeta = ctx.dxdq[nm:]
        free = beta > 1e-9  # a weight at zero moves with its bound (0): its row is 0·Δθ ≤ 0
        return -dbeta[free], beta[free]


# ---------------------------------------------------------------------- criteria
def criterion_hessian(ctx: StepContext) -> np.ndarray:
    cfg, n = ctx.config, ctx.model.n
    if cfg.criterion == "min_norm":
        return np.eye(n)
    if cfg.criterion == "weighted":
        m, d = ctx.model.m, ctx.model.d
        d.qpos[:] = ctx.st.qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_crb(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        W = ctx.st.G.T @ M @ ctx.st.G
        return W + 1e-6 * np.trace(W) / n * np.eye(n)
    df = ctx.dfdq
    if cfg.weight == "normalised":
        df = df / ctx.model.muscle.f0[:, None]
    H = df.T @ df
    scale = max(1e-12, np.trace(H) / n)
    return H + cfg.damping * scale * np.eye(n)


# ---------------------------------------------------------------------- one step
@dataclass
class StepResult:
    dtheta: np.ndarray
    status: str
    dropped: tuple[str, ...] = ()
    qp_ms: float = 0.0
    scale: float = 1.0  # the pelvis-task scale of the QP that was solved
    soft_pelvis: bool = False


def stack_qp(H, lo, hi, task_rows, con_rows, scale=1.0, drop=frozenset(), soft_pelvis=False):
    """The step QP in daqp's form: min ½xᵀHx + fᵀx, lo ≤ x ≤ hi, bl ≤ A x ≤ bu (equalities first).

    Returns (H, f, A, bu, bl, sense, n_equalities). `scale` shrinks the pelvis task, `drop` names
    constraints left out, `soft_pelvis` turns the pelvis task into a heavily weighted objective.
    """
    n = H.shape[0]
    Aeq, beq = [], []
    Hs = H.copy()
    f = np.zeros(n)
    for t, J, e in task_rows:
        pelvis = isinstance(t, PelvisPosition)
        e = e * scale if pelvis else e
        # The last-resort plan trades the pelvis position and orientation off in least squares;
        # the toes stay hard.
        relaxed = soft_pelvis and (pelvis or (isinstance(t, BodyOrientation) and t.body == "pelvis"))
        if getattr(t, "soft", False) or relaxed:
            w = 1e3 * max(1.0, np.trace(H) / n)
            Hs += w * J.T @ J
            f -= w * J.T @ e
            continue
        Aeq.append(J)
        beq.append(e)
    Ain, bin_ = [], []
    for c, G, h in con_rows:
        if c.name in drop or G.shape[0] == 0:
            continue
        if isinstance(c, MuscleBounds) and "muscle lower rows" in drop and c.lower:
            G, h = G[: c.n_upper_rows], h[: c.n_upper_rows]
        Ain.append(G)
        bin_.append(h)
    A = np.vstack(Aeq + Ain) if Aeq or Ain else np.zeros((0, n))
    neq = sum(len(b) for b in beq)
    bu = np.concatenate([hi] + beq + bin_)
    bl = np.concatenate([lo] + beq + [np.full(len(b), -np.inf) for b in bin_])
    sense = np.zeros(len(bu), dtype=np.int32)
    sense[n:n + neq] = _EQ
    return Hs, f, A, bu, bl, sense, neq


def step_bounds(ctx: StepContext) -> tuple[np.ndarray, np.ndarray]:
    """Simple bounds on Δθ: joint limits ∩ trust region (a posture already past a limit may stay)."""
    model, cfg = ctx.model, ctx.config
    n = model.n
    lo = np.full(n, -cfg.max_joint_step)
    hi = np.full(n, cfg.max_joint_step)
    qj = ctx.q[model.nq_root:]
    j = slice(model.n_root, None)
    lo[j] = np.minimum(np.maximum(model.lower[j] - qj, -cfg.max_joint_step), 0.0)
    hi[j] = np.maximum(np.minimum(model.upper[j] - qj, cfg.max_joint_step), 0.0)
    return lo, hi


def solve_step(ctx: StepContext, tasks: Sequence, constraints: Sequence) -> StepResult:
    """Stack tasks (equalities), constraints (inequalities) and the criterion into one QP (daqp).

    If the QP is infeasible, the pelvis task is scaled down, then constraints that are linear
    predictions (muscle lower rows, then upper rows) are dropped — reported in `dropped` — and
    finally the pelvis task becomes a least-squares objective. Hard constraints (toes, floor,
    joint limits, polygon) are never dropped: if even they cannot be met, Δθ = 0.
    """
    t0 = time.perf_counter()
    cfg = ctx.config
    n = ctx.model.n
    H = criterion_hessian(ctx)
    lo, hi = step_bounds(ctx)

    task_rows = [(t, *t.rows(ctx)) for t in tasks]
    con_rows = [(c, *c.rows(ctx)) for c in constraints]

    relaxed_rows = None

    def attempt(scale: float, drop: set, soft_pelvis: bool):
        nonlocal relaxed_rows
        rows = con_rows
        # Near-floor points count as support in the last-resort plan only when a soft target
        # (a heel marker in retargeting) can bring a lifted heel back down within the step.
        if soft_pelvis and any(getattr(t, "soft", False) for t in tasks):
            if relaxed_rows is None:
                relaxed_rows = [(c, *(SupportPolygon(near=0.01).rows(ctx) if isinstance(c, SupportPolygon) else (G, h)))
                                for c, G, h in con_rows]
            rows = relaxed_rows
        Hs, f, A, bu, bl, sense, neq = stack_qp(H, lo, hi, task_rows, rows, scale, drop, soft_pelvis)
        x, _, flag, _ = daqp.solve(Hs, f, A, bu, bl, sense)
        if flag != 1:
            return None
        # Accept only verified solutions: daqp has been seen to return non-optimal exits.
        r = A @ x
        if neq and np.abs(r[:neq] - bu[n:n + neq]).max() > 1e-5:
            return None
        if neq < len(r) and (r[neq:] - bu[n + neq:]).max(initial=-1) > 1e-6:
            return None
        if (x - hi).max() > 1e-9 or (lo - x).max() > 1e-9:
            return None
        return x

    plans = [(1.0, set(), False), (0.5, set(), False), (0.2, set(), False),
             (1.0, {"muscle lower rows"}, False), (0.2, {"muscle lower rows"}, False),
             (1.0, {MuscleBounds.name}, False), (0.2, {MuscleBounds.name}, False),
             (1.0, {MuscleBounds.name, ContactForceBounds.name}, False),
             (1.0, {MuscleBounds.name, ContactForceBounds.name}, True)]
    if cfg.lower_rows == "off":
        plans = [(s, d | {"muscle lower rows"}, p) for s, d, p in plans]
    for scale, drop, soft in plans:
        x = attempt(scale, drop, soft)
        if x is not None:
            status = "ok"
            if soft:
                status = "pelvis task not met"
            elif scale < 1.0:
                status = "pelvis step reduced"
            dropped = tuple(sorted(drop))
            if dropped and cfg.lower_rows != "off":
                status += "; dropped " + ", ".join(dropped)
            return StepResult(x, status, dropped, (time.perf_counter() - t0) * 1e3, scale, soft)
    return StepResult(np.zeros(n), "no feasible step", (), (time.perf_counter() - t0) * 1e3)


# ---------------------------------------------------------------------- the solver
@dataclass
class IKState:
    """Outcome of `IK.solve` for one target."""

    q: np.ndarray
    status: str
    iterations: int
    pelvis_error: float
    toe_drift: float
    statics: StaticsResult | None
    state: State
    step_ms: list = field(default_factory=list)


@dataclass(frozen=True)
class Goal:
    """Targets of one IK solve (world frame, m): the pelvis position (NaN = free axis), optionally
    the pelvis orientation (3×3) and per-side toes poses {"r"|"l": (pos (3,), mat (3,3))};
    sides not given keep their toes where they were at `reset`."""

    pelvis: np.ndarray
    pelvis_mat: np.ndarray | None = None
    feet: dict | None = None
    segments: dict | None = None  # extra pose targets: body name -> (pos (3,), mat (3,3) or None)

    def is_valid(self) -> bool:
        p = np.asarray(self.pelvis, float)
        arrays = [] if self.pelvis_mat is None else [np.asarray(self.pelvis_mat, float)]
        for pos, mat in list((self.feet or {}).values()) + list((self.segments or {}).values()):
            arrays += [np.asarray(pos, float)] + ([] if mat is None else [np.asarray(mat, float)])
        return (p.shape == (3,) and not np.isinf(p).any() and not np.isnan(p).all()
                and all(np.isfinite(a).all() for a in arrays))


class IK:
    """Iterates `solve_step` on a model; warm-starts from its last posture (for `track`)."""

    def __init__(self, model: Model, config: IKConfig = IKConfig(), q0: np.ndarray | None = None):
        self.model = model
        self.config = config
        model.set_joint_limits(config.joint_limits)
        self.statics = Statics(model, config.ground, heel_pad=config.heel_pad, heel_spring=config.heel_spring)
        self.q0 = model.standing_posture() if q0 is None else np.array(q0, float)
        self.reset()

    _sens_cache = None
    _last_eval = None

    def current_state(self) -> State:
        """Geometry at the current posture (bodies, contacts, COM; no force bounds), reusing the
        evaluation the last step's check made when the posture is that step's result."""
        last = self._last_eval
        if last is not None and last[0] is self.q:
            return last[1]
        return self.model.evaluate(self.q, bodies=self._bodies(), bounds=False)

    def reset(self, q: np.ndarray | None = None) -> None:
        self._sens_cache = None
        self.q = (self.q0 if q is None else np.asarray(q, float)).copy()
        st = self.model.evaluate(self.q, bodies=self._bodies())
        self.toes = {s: (st.body_pos[f"toes_{s}"].copy(), st.body_mat[f"toes_{s}"].copy()) for s in SIDES}
        self.pelvis0 = st.body_pos["pelvis"].copy()
        self.pelvis_mat0 = st.body_mat["pelvis"].copy()

    def _bodies(self):
        return self._extra_bodies + ("pelvis", "toes_r", "toes_l")

    _extra_bodies: tuple = ()

    def _use_goal_bodies(self, goal) -> None:
        if isinstance(goal, Goal) and goal.segments:
            extra = tuple(b for b in goal.segments if b not in ("pelvis", "toes_r", "toes_l"))
            for b in extra:
                self.model.resolve_segment(b)  # unknown names: a clear ModelError
            self._extra_bodies = extra

    def tasks_for(self, goal) -> list:
        """Task objects for a `Goal` (or a bare pelvis position)."""
        goal = goal if isinstance(goal, Goal) else Goal(np.asarray(goal, float))
        cfg = self.config
        axes = (2,) if cfg.pelvis == "height" else (0, 1, 2)
        tasks = [PelvisPosition(np.asarray(goal.pelvis, float), axes)]
        if goal.pelvis_mat is not None:
            tasks.append(BodyOrientation("pelvis", np.asarray(goal.pelvis_mat, float), "pelvis orientation"))
        elif cfg.pelvis_orientation == "fixed":
            tasks.append(BodyOrientation("pelvis", self.pelvis_mat0, "pelvis orientation"))
        feet = goal.feet or {}
        for s in SIDES:
            p, R = feet.get(s, self.toes[s])
            tasks.append(BodyFixed(f"toes_{s}", np.asarray(p, float), np.asarray(R, float), f"toes_{s} fixed"))
        for body, (p, R) in (goal.segments or {}).items():
            if R is None:
                tasks.append(SegmentPosition(body, np.asarray(p, float), f"{body} position"))
            else:
                tasks.append(BodyFixed(body, np.asarray(p, float), np.asarray(R, float), f"{body} pose"))
        return tasks

    def constraints(self) -> list:
        cons = [FloorContact(), SupportPolygon()]
        if self.config.criterion == "muscle":
            cons.append(MuscleBounds(lower=self.config.lower_rows == "hard"))
            cons.append(ContactForceBounds())
            if self.config.contact_complementarity:
                cons.append(LoadedContactsStay())
        return cons

    def context(self, q: np.ndarray) -> StepContext:
        m = self.model
        st = m.evaluate(q, bodies=self._bodies())
        mask = self.statics.contact_mask(st, self.config.contact_tol)
        res, dfdq = None, None
        if self.config.criterion == "muscle":
            res = self.statics.solve(st, mask)
            if res.feasible:
                cached = self._sens_cache
                # Reused while the contact set (and so the unknowns) is the same; a changed active
                # set only makes the reused ∂f/∂θ an approximation, which is what N > 1 accepts.
                reuse = (cached is not None and cached[0] < self.config.sensitivity_every
                         and np.array_equal(cached[1], mask) and cached[2].shape == res.sense.shape)
                if reuse:
                    dfdq, dxdq = cached[3], cached[4]
                    self._sens_cache = (cached[0] + 1, *cached[1:])
                else:
                    dfdq, dxdq = self.statics.sensitivity(q, res, st, full=True)
                    self._sens_cache = (1, mask.copy(), res.sense.copy(), dfdq, dxdq)
                return StepContext(m, self.config, q, st, mask, res, dfdq, dxdq)
        return StepContext(m, self.config, q, st, mask, res, dfdq)

    def step(self, pelvis_target) -> tuple[np.ndarray, StepResult, StepContext]:
        """One IK step from the current posture toward a `Goal` or pelvis target (world, m)."""
        ctx = self.context(self.q)
        tasks = self.tasks_for(pelvis_target)
        if self.config.criterion == "muscle" and ctx.dfdq is None:
            # Infeasible statics: no gradient of the muscle forces; fall back to the minimum-norm
            # step for this step only, and say so.
            ctx = replace(ctx, config=replace(self.config, criterion="min_norm"))
            sr = solve_step(ctx, tasks, [FloorContact(), SupportPolygon()])
            sr.status = "statics infeasible (" + (ctx.statics.status if ctx.statics else "?") + "); min_norm step"
        else:
            sr = solve_step(ctx, tasks, self.constraints())
        q = self._checked(ctx, sr, tasks)
        return q, sr, ctx

    HARD_TOL = 1e-3  # m: toes off their pose / a point below the floor beyond this is refused

    def _checked(self, ctx: StepContext, sr: StepResult, tasks: Sequence) -> np.ndarray:
        """q ⊕ Δθ, shortened until the hard constraints still hold on the real (nonlinear) model.

        The QP meets the toes task and the floor only to first order (and the last-resort plan
        counts points near the floor as support); a step can leave the toes millimetres off, a
        point below the floor, or (last-resort plan) the COM outside the polygon of the points
        really in contact. Such a step is halved (up to 4 times) and otherwise not taken.
        """
        feet = [t for t in tasks if isinstance(t, BodyFixed)]

        # The polygon is checked after the last-resort plan only: that plan counts points near the
        # floor as support, so its step must be shown to leave the COM over real contacts. A step
        # of the other plans keeps the COM inside the polygon of the contacts it started from; a
        # heel it lifts leaves that set, and the next iterations move the COM over the rest.
        check_polygon = sr.soft_pelvis

        def violation(st: State) -> float:
            drift = max(t.error(st) for t in feet)
            below = max(0.0, -float(st.contact_pos[:, 2].min()) - (ctx.config.heel_pad if ctx.config.heel_spring > 0 else 0.0))
            out = _outside_polygon(st, self.statics.contact_mask(st, ctx.config.contact_tol)) if check_polygon else 0.0
            return max(drift, below, out)

        before = None  # computed only when a step is not plainly within tolerance
        d = sr.dtheta
        for _ in range(5):
            q = self.model.integrate(self.q, d)
            st_new = self.model.evaluate(q, bodies=self._bodies(), bounds=False)
            after = violation(st_new)
            if after > self.HARD_TOL and before is None:
                before = violation(ctx.st)
            if after <= max(before or 0.0, self.HARD_TOL):
                self._last_eval = (q, st_new)  # solve() reuses it for its stopping test
                if d is not sr.dtheta:
                    sr.status += "; step shortened to keep the hard constraints"
                    sr.dtheta = d
                return q
            d = 0.5 * d
        sr.status = "step refused: it would break the toes, floor or support-polygon constraint"
        sr.dtheta = np.zeros_like(sr.dtheta)
        return self.q.copy()

    def solve(self, pelvis_target, max_iter: int = 40, tol: float = 2e-4) -> IKState:
        """Iterate steps until the targets are reached (or no progress). Never returns NaN.

        `pelvis_target`: a `Goal`, or the pelvis position (3,) with the toes kept in place.
        """
        target = pelvis_target if isinstance(pelvis_target, Goal) else Goal(np.asarray(pelvis_target, float))
        if not target.is_valid():
            st = self.model.evaluate(self.q, bodies=self._bodies())
            return IKState(self.q.copy(), "invalid target (NaN/inf)", 0, float("nan"), self._drift(st), None, st)
        self._use_goal_bodies(target)
        times = []
        status = "ok"
        it = 0
        all_tasks = self.tasks_for(target)
        task = all_tasks[0]
        # Convergence and drift are judged on the hard tasks; soft targets may stay unmet.
        feet_tasks = [t for t in all_tasks if isinstance(t, BodyFixed)]
        for it in range(1, max_iter + 1):
            t0 = time.perf_counter()
            q, sr, ctx = self.step(target)
            times.append((time.perf_counter() - t0) * 1e3)
            moved = np.abs(sr.dtheta).max()
            self.q = q
            status = sr.status
            if sr.status == "no feasible step":
                break
            st_it = self.current_state()
            err = max([task.error(st_it)] + [t.error(st_it) for t in feet_tasks])
            # Converged only with the COM over the points really in contact: a step that lifted a
            # heel leaves the COM to be brought over the rest by the next iterations.
            outside = _outside_polygon(st_it, self.statics.contact_mask(st_it, self.config.contact_tol))
            if err < tol and moved < 1e-3 and outside <= 1e-4:
                break
            if moved < 1e-7:
                break
        st = self.model.evaluate(self.q, bodies=self._bodies())
        res = self.statics.solve(st, self.statics.contact_mask(st, self.config.contact_tol))
        perr = task.error(st)
        drift = max(t.error(st) for t in feet_tasks)
        outside = _outside_polygon(st, self.statics.contact_mask(st, self.config.contact_tol))
        if outside > self.HARD_TOL:
            status = f"COM {outside * 1000:.0f} mm outside the support polygon"
        elif perr > 1e-3 and "not met" not in status:
            status = f"pelvis task not met ({perr * 1000:.1f} mm short)"
        elif perr <= 1e-3 and drift <= 1e-3 and (res is None or res.feasible):
            # The targets are met within 1 mm at a statically feasible posture: whatever fallback
            # the last step needed (nothing feasible left to do, a relaxed plan), the result is ok.
            status = "ok"
        return IKState(self.q.copy(), status, it, perr, drift, res, st, times)

    def _drift(self, st: State) -> float:
        return max(float(np.linalg.norm(st.body_pos[f"toes_{s}"] - self.toes[s][0])) for s in SIDES)

    def track(self, targets: Iterable, progress=None) -> list[IKState]:
        """Follow a sequence of `Goal`s (or pelvis targets), warm-starting each frame from the last."""
        out = []
        for k, t in enumerate(targets):
            out.append(self.solve(t))
            if progress:
                progress(k)
        return out


# ---------------------------------------------------------------------- the loop's solver
class LoopSolver:
    """`PostureSolver` for the control loop: one IK step per tick toward the pelvis target."""

    def __init__(self, criterion: str = "muscle", steps_per_tick: int = 1, model: Model | None = None, **cfg):
        self.model = model or Model()
        self.ik = IK(self.model, IKConfig(criterion=criterion, **cfg))
        self.steps = steps_per_tick
        self.joint_names = self.model.joint_names

    def reset(self) -> SolveResult:
        self.ik.reset()
        return SolveResult(self.model.joint_angles(self.ik.q))

    def _pelvis_mat(self, rpy):
        """Pelvis orientation target: roll/pitch/yaw relative to the start posture's pelvis."""
        if rpy is None:
            return None
        return _rpy_to_mat(np.asarray(rpy, float)) @ self.ik.pelvis_mat0

    def _feet(self, feet):
        """Toes targets from `Targets.feet` ({"left"|"right": world position}); orientation kept."""
        if not feet:
            return None
        out = {}
        for name, pos in feet.items():
            side = {"left": "l", "right": "r"}.get(name)
            if side is None:
                raise ValueError(f"unknown foot {name!r}: use 'left' or 'right'")
            out[side] = (np.asarray(pos, float), self.ik.toes[side][1])
        return out

    def step(self, targets: Targets) -> SolveResult:
        t0 = time.perf_counter()
        off = np.asarray(targets.pelvis_offset, float)
        if off.shape != (3,) or np.isinf(off).any() or np.isnan(off).all():
            return SolveResult(self.model.joint_angles(self.ik.q), "invalid target (NaN/inf)", 0.0)
        target = self.ik.pelvis0 + np.where(np.isnan(off), np.nan, off)
        goal = Goal(target, self._pelvis_mat(targets.pelvis_rpy), self._feet(targets.feet))
        if not goal.is_valid():
            return SolveResult(self.model.joint_angles(self.ik.q), "invalid target (NaN/inf)", 0.0)
        status = "ok"
        for _ in range(self.steps):
            q, sr, _ = self.ik.step(goal)
            if np.isfinite(q).all():
                self.ik.q = q
            status = sr.status
        return SolveResult(self.model.joint_angles(self.ik.q), status, (time.perf_counter() - t0) * 1e3)


def _rpy_to_mat(rpy) -> np.ndarray:
    """Rotation matrix of roll/pitch/yaw (rad) about the world x, y, z axes (R = Rz·Ry·Rx)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def make_loop_solver(criterion: str = "muscle", rate_hz: float = 200, **cfg) -> LoopSolver:
    """The solver the control loop uses (`muscleik run --criterion ...`).

    At loop rates the target moves ≈ 1 mm per tick, so ∂f/∂θ is refreshed every 4th tick
    (and whenever the contact or active set changes) unless `sensitivity_every` says otherwise.
    """
    cfg.setdefault("sensitivity_every", 4 if rate_hz >= 100 else 1)
    return LoopSolver(criterion, **cfg)
