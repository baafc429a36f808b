"""Static inverse dynamics with ground contact, and Crowninshield's static optimisation.

One QP per posture (paper eq. 16-17): unknowns are the muscle tensions f and, with the `contact`
ground model, the forces of the foot points in contact (unilateral, linearised friction pyramid):

    minimise  Σ (f_i / A_i)² + w_λ Σ β²          (A_i ∝ peak isometric force)
    s.t.      B f + Σ J_cᵀ D β = −τ_gravity+loads   for every DOF, floating base included
              f_min(θ) ≤ f ≤ f_max(θ),  β ≥ 0.

With the `prescribed` ground model (the paper's order) the ground force is computed first (body
weight split between the feet by the lever rule on the COM, each foot's force at a centre of
pressure under the COM, clipped to the foot) and only the joint rows are solved for f; the
floating-base rows are reported as the balance residual.

∂f/∂θ comes from implicit differentiation of the KKT system with the active set fixed; the model
derivatives it needs (∂B/∂θ, ∂J_c/∂θ, ∂τ/∂θ, ∂f_bounds/∂θ) are in closed form on the fitted muscle
geometry (the path polynomials' second derivatives, the chain formulas of muscleik.kinematics)
and forward differences of the MuJoCo model quantities on the exact one (as MuJoCo's own mjd_*
derivatives are); the result is checked against finite differences of the whole solve in the
tests. A warm solve first checks (and may correct) the last active set in a compiled kernel;
daqp solves what that does not. The per-step work (the equilibrium matrix, the warm solve's report,
the closed-form derivatives' assembly and the KKT solve of ∂x/∂θ) runs in compiled kernels that
repeat their array versions operation for operation and give the same bits (∂x/∂θ and the
equilibrium matrix are compared with theirs at the first use in a process); the array versions stay
as the fallback and the tests' reference.
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass, field
from typing import Sequence

import daqp
import mujoco
import numpy as np
import scipy.linalg
import scipy.linalg.lapack

try:  # the compiled active-set solve (a dependency); `Statics._on_active_set` is its array version
    import numba
except ImportError:  # pragma: no cover
    numba = None

from muscleik.kinematics import KinematicTerms, _ancestor_pairs, _contracted_kernel, _force_kernel, _gravity_kernel
from muscleik.paths import MuscleHessians
from muscleik.model import GRAVITY, SIDE_NAMES, SIDES, Model, State

GROUND_MODELS = ("contact", "prescribed")
FRICTION = 0.8
CONTACT_TOL = 1e-3  # m: a point this close to the floor may carry force
_EQ = 5  # daqp sense: equality
# The daqp workspace kept per problem size (`Statics._daqp_warm`) is updated with each solve's
# constraints. On some problem sequences (the dynamics of an overground walk: root residuals,
# changing demand) every *updated* solve was seen to cycle to daqp's iteration limit (10⁴
# iterations, ≈ 0.12 s) where a fresh daqp.solve of the same problem takes ≈ 60. So the workspace
# attempt gets a smaller limit (its failures fall through to the fresh cold solve), and a
# workspace whose failures a fresh solve rescued this many times in a row is no longer used (the
# warm-started first attempt is then a fresh daqp.solve, with the same limit). The cold attempts
# run with the same limit first, and uncapped only when all of them stopped (see `Statics.solve`).
WORKSPACE_ITER_LIMIT = 1000
WORKSPACE_MAX_FAILURES = 3
_ACTIVE, _LOWER = 1, 2
_DAQP_INFEASIBLE, _DAQP_ITERLIMIT = -1, -4  # daqp's exit flags: no feasible point, stopped at its iteration limit
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
_NO_ROWS = np.zeros(0, bool)  # no active inequality rows
_NO_ROWS.setflags(write=False)


def _columns(coords):
    """Coordinate indices as an index: a slice when they are contiguous (numpy copies nothing
    then), else the list."""
    c = coords
    if len(c) and c[-1] - c[0] + 1 == len(c) and all(b - a == 1 for a, b in zip(c, c[1:])):
        return slice(c[0], c[-1] + 1)
    return c


class StaticsError(RuntimeError):
    """The static problem could not be solved (solver failure, not infeasibility)."""


def pyramid_basis(mu: float = FRICTION) -> np.ndarray:
    """3×4 edges of the linearised friction cone: n ± μ t1, n ± μ t2 (world z is the normal)."""
    return np.array([[mu, -mu, 0.0, 0.0], [0.0, 0.0, mu, -mu], [1.0, 1.0, 1.0, 1.0]])


ACTIVE_SET_TOL = 1e-9  # relative: bound, row and multiplier-sign violations a warm active set may have to be accepted
# A warm active set that is not optimal is corrected in place this many times (every bound the
# solution crosses fixed, every bound with a wrong-sign multiplier freed, at once) before daqp
# is asked: along a path of postures the optimum's active set differs from the last one by one
# or two bounds, and a correction costs one small factorisation, not daqp's setup.
ACTIVE_SET_CORRECTIONS = 0


@dataclass(frozen=True)
class ActiveSetSolution:
    """A statics solution on a known active set, with the factorisation its KKT system had:
    reused by the sensitivity, whose KKT matrix is the same."""

    q: np.ndarray  # the posture it was solved at
    x: np.ndarray
    lam: np.ndarray  # in daqp's layout: bounds, equality rows, inequality rows
    fixed: np.ndarray  # (nx,) bool: unknowns at a bound
    act: np.ndarray  # (inequality rows,) bool: active ones
    A: np.ndarray  # equality rows then the active inequality rows
    b: np.ndarray
    cho: np.ndarray  # lower Cholesky factor of S = A_F H_F⁻¹ A_Fᵀ
    AfH: np.ndarray  # A_F H_F⁻¹
    Af: np.ndarray


@dataclass
class StaticsResult:
    """Solution of one static optimisation. Forces in N, residuals in N or N·m."""

    feasible: bool
    forces: np.ndarray  # (m,) muscle tensions
    contact_mask: np.ndarray  # (k,) which contact points carried force
    contact_forces: np.ndarray  # (k, 3) world-frame forces of every point (0 where not in contact)
    residual: float  # max |equilibrium error| over the solved rows
    base_residual: np.ndarray  # (6,) floating-base imbalance (prescribed model; ~0 for contact)
    ground: str
    status: str
    infeasible_dofs: list = field(default_factory=list)  # [(coordinate, shortfall N or N·m)]
    active_lower: np.ndarray | None = None
    active_upper: np.ndarray | None = None
    solve_ms: float = 0.0
    cost: float = 0.0
    # Root residual actuators (dynamic demand, `residual_weight` given): world-frame force (N)
    # and moment (N·m, about the root origin); zero when the problem has none.
    residual_force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    residual_moment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # Internals for the sensitivity (the problem's demand and residual weights: rebuild it).
    x: np.ndarray | None = None
    multipliers: np.ndarray | None = None
    sense: np.ndarray | None = None
    demand: np.ndarray | None = None
    residual_weight: tuple | None = None
    system: tuple | None = None  # (q, A, b, C, d) the problem was built from, reused by `problem_derivatives`
    kkt: ActiveSetSolution | None = None  # the active-set factorisation, when the solve made one

    def grf_vertical(self, model: Model) -> dict[str, float]:
        out = {}
        for s in SIDES:
            idx = [i for i, c in enumerate(model.contacts) if c.side == s]
            out[SIDE_NAMES[s]] = float(self.contact_forces[idx, 2].sum())
        return out

    def top_muscles(self, model: Model, count: int = 10) -> dict[str, float]:
        order = np.argsort(-self.forces)[:count]
        return {model.muscle_names[i]: float(self.forces[i]) for i in order}


@dataclass
class ProblemDerivatives:
    """∂/∂θ of the active system of one static optimisation (interface of ∂f/∂θ and ∇E).

    The active system: rows = the equality rows (equilibrium) then the active inequality rows
    (heel-pad capacity), nx unknowns (muscle tensions, then contact pyramid weights). For each
    differentiated coordinate c = coords[j]: dA[j] = ∂A/∂θ_c, db[j] = ∂b/∂θ_c, and dbound[j] =
    ∂(value of the active bound)/∂θ_c for the unknowns at a bound (0 for the free ones).
    Units: A in m (moment arms) or 1 (contact rows), b in N·m or N, bounds in N; per rad or m.

    The closed-form path keeps ∂A/∂θ factored (the muscle lengths' Hessian and the contact
    Jacobians' derivatives): `dA_x` and `nu_dA` contract it without building the dense
    (coords × rows × nx) array, which `dA` builds on first use.
    """

    coords: list
    A: np.ndarray  # (rows, nx) active system at q
    b: np.ndarray  # (rows,)
    x: np.ndarray  # (nx,) solution
    fixed: np.ndarray  # (nx,) bool: unknown at an active bound
    at_lower: np.ndarray  # (nx,) bool: ... at its lower bound
    n_muscles: int
    hessian: np.ndarray  # (nx,) diagonal of the QP's Hessian
    db: np.ndarray  # (len(coords), rows)
    dbound: np.ndarray  # (len(coords), nx)
    dA_dense: np.ndarray | None = None  # (len(coords), rows, nx), or built from the factors:
    muscle_hessians: MuscleHessians | None = None  # ∂²L/∂θ² per muscle: muscle block of dA[j] = −H[:, :, c]ᵀ
    kinematics: KinematicTerms | None = None  # the contact Jacobians' derivatives, contracted on demand
    points: np.ndarray | None = None  # (k',) contact points with pyramid columns, in column order
    friction_basis: np.ndarray | None = None  # (3, 4) pyramid edges D
    factor: ActiveSetSolution | None = None  # the statics' KKT factorisation, when it is this system's
    _contact_dJ: np.ndarray | None = field(default=None, repr=False)
    _coords_arr: tuple | None = field(default=None, repr=False)
    _cols: tuple | None = field(default=None, repr=False)

    @property
    def columns(self):
        """`coords` as an index: a slice when they are contiguous (numpy copies nothing then),
        else the list."""
        c = self._cols
        if c is None or c[0] is not self.coords:
            c = self._cols = (self.coords, _columns(self.coords))
        return c[1]

    @property
    def length_hessian(self) -> np.ndarray:
        """(muscles, n, n) ∂²L/∂θ², dense."""
        return self.muscle_hessians.dense()

    @property
    def contact_dJ(self) -> np.ndarray:
        """(k', 3, n, len(coords)) ∂J/∂θ_c of the points with pyramid columns (built on first use:
        the step itself only needs its contractions, `dA_x` and `nu_dA`)."""
        if self._contact_dJ is None:
            dJ = self.kinematics.point_jacobian_derivatives()[: self.kinematics.n_contacts]
            self._contact_dJ = dJ[self.points][..., self.coords]
        return self._contact_dJ

    @property
    def dA(self) -> np.ndarray:
        """(len(coords), rows, nx) ∂A/∂θ_c."""
        if self.dA_dense is None:
            nc, nr, nx = len(self.coords), len(self.b), len(self.x)
            n, nm = self.muscle_hessians.n, self.n_muscles
            dA = np.zeros((nc, nr, nx))
            dA[:, :n, :nm] = -self.length_hessian[:, :, self.coords].transpose(2, 1, 0)
            k = len(self.points)
            if k:
                blocks = self.contact_dJ.transpose(3, 2, 0, 1) @ self.friction_basis  # (nc, n, k', 4)
                dA[:, :n, nm:nm + 4 * k] = blocks.reshape(nc, n, 4 * k)
            self.dA_dense = dA
        return self.dA_dense

    def dA_x(self, v: np.ndarray | None = None) -> np.ndarray:
        """(len(coords), rows): ∂A/∂θ_c · v for every coordinate (v defaults to the solution x)."""
        v = self.x if v is None else v
        if self.dA_dense is not None:
            return self.dA_dense @ v
        n, nm = self.muscle_hessians.n, self.n_muscles
        out = np.zeros((len(self.coords), len(self.b)))
        Hv = self.muscle_hessians.weighted(v[:nm])  # Σ_i v_i ∂²L_i
        k = len(self.points)
        if k:
            # Σ_p F_p·∂J_p/∂θ with the points' forces F = D β: the generalised force's stiffness
            F = v[nm:nm + 4 * k].reshape(k, 4) @ self.friction_basis.T  # (k', 3) point forces
            Hv = Hv - self.kinematics.force_stiffness(F, self.points)
        out[:, :n] = -Hv[:, self.columns].T
        return out

    def nu_dA(self, nu: np.ndarray) -> np.ndarray:
        """(len(coords), nx): νᵀ ∂A/∂θ_c for every coordinate (ν over the rows)."""
        if self.dA_dense is not None:
            return nu @ self.dA_dense
        n, nm = self.muscle_hessians.n, self.n_muscles
        k = len(self.points)
        out = np.zeros((len(self.coords), len(self.x)))
        # Σ_a ν_a ∂²L_i/∂θ_a∂θ_c = (∂²L_i ν)_c: the Hessians are symmetric
        cols = self.columns
        out[:, :nm] = -self.muscle_hessians.apply(nu[:n])[:, cols].T
        if k:
            nJ = self.kinematics.contracted_point_derivatives(nu[:n], self.points)[..., cols]  # (k', 3, nc)
            nc = nJ.shape[2]
            # one (nc·k', 3) × (3, 4) product
            out[:, nm:nm + 4 * k] = (nJ.transpose(2, 0, 1).reshape(nc * k, 3) @ self.friction_basis).reshape(nc, 4 * k)
        return out

    def multipliers(self) -> np.ndarray:
        """Equality multipliers ν of the active rows, from stationarity on the free unknowns:
        H_F x_F + A_Fᵀ ν = 0 (the QP has no linear term)."""
        free = ~self.fixed
        return np.linalg.lstsq(self.A[:, free].T, -self.hessian[free] * self.x[free], rcond=None)[0]

    def solve_kkt(self, nu: np.ndarray | None = None) -> np.ndarray:
        """∂x/∂θ (nx, len(coords)) by implicit differentiation of the KKT system, active set fixed.

        With the diagonal Hessian the KKT matrix [[H_F, A_Fᵀ], [A_F, 0]] is solved through its
        Schur complement S = A_F H_F⁻¹ A_Fᵀ (rows × rows, small), Cholesky-factored once for the
        multipliers and every coordinate; a rank-deficient A_F falls back to a least-squares
        solve of the whole KKT matrix. Computed by `_kkt_kernel` where it applies (the same
        operations in the same order as `solve_kkt_numpy`, so the same bits), else by the arrays.
        """
        out = self._solve_kkt_compiled(nu)
        if out is not None:
            return out[:, self.coords]
        return self.solve_kkt_numpy(nu)

    def _solve_kkt_compiled(self, nu: np.ndarray | None = None, n: int | None = None) -> np.ndarray | None:
        """`solve_kkt` through `_kkt_kernel` as (nx, n) (n: the model's coordinates, default the
        Hessians'), zero in the columns not differentiated; None where the kernel does not apply
        (dense ∂A/∂θ, no compiled kinematics, a Schur complement that is not positive definite,
        or a kernel found not to reproduce the arrays' bits, see `_kernel_agrees`)."""
        global _KKT_KERNEL_OK
        H, kin = self.muscle_hessians, self.kinematics
        if (_KKT_KERNEL_OK is False or self.dA_dense is not None or H is None or kin is None
                or not kin.compiled or (n is not None and n != H.n)):
            return None
        if self.factor is not None:  # the statics' own factorisation of this active set
            cho, AfH, Af = self.factor.cho, self.factor.AfH, self.factor.Af
            if not (_contiguous(Af) and _contiguous(AfH)):
                return None  # the kernel's BLAS calls are numpy's for these layouts only
        else:
            cho = AfH = Af = _EMPTY2  # the kernel factors A_F H_F⁻¹ A_Fᵀ as `solve_kkt_numpy` does
        if not H.blocks.flags.c_contiguous:
            return None
        nu_given = nu is not None
        nu_in = _EMPTY1 if nu is None else np.ascontiguousarray(nu, dtype=float)
        pairs, mutual = _ancestor_pairs(kin.anc)
        coords = self._coord_array()
        out = np.zeros((len(self.x), H.n))
        status = _kkt_solve(H.blocks, H.coords, H.n, self.x, nu_in, self.friction_basis, coords, self.fixed,
                            self.db, self.dbound, self.A, self.hessian, AfH, Af, cho, kin.cdof, kin.J_points,
                            self._points64(), pairs, mutual, kin.dof_coord, kin.G, kin.curvature, out)
        ok = status == 0
        if not ok:
            return None
        if _KKT_KERNEL_OK is None:
            _KKT_KERNEL_OK = _kernel_agrees("∂x/∂θ", out[:, coords], self.solve_kkt_numpy(nu_in if nu_given else None))
            if not _KKT_KERNEL_OK:
                return None
        return out

    def _points64(self) -> np.ndarray:
        """`points` as int64 (the compiled kinematics' index type)."""
        p = self.points
        return p if p.dtype == np.int64 else p.astype(np.int64)

    def _coord_array(self) -> np.ndarray:
        """`coords` as an int64 array (kept: the coordinates do not change)."""
        c = self._coords_arr
        if c is None or c[0] is not self.coords:
            c = self._coords_arr = (self.coords, np.asarray(self.coords, np.int64))
        return c[1]

    def solve_kkt_numpy(self, nu: np.ndarray | None = None) -> np.ndarray:
        """`solve_kkt` as array operations: dense ∂A/∂θ, models without the compiled terms, and
        the reference the compiled kernel is checked against."""
        free = ~self.fixed
        fixed = self.fixed
        A, x, h = self.A, self.x, self.hessian
        nf, ne = int(free.sum()), A.shape[0]
        hinv = 1.0 / h[free]
        dxX = self.dbound[:, fixed]  # (nc, nfixed)
        r2 = self.db - self.dA_x() - dxX @ A[:, fixed].T  # (nc, rows)
        try:
            if self.factor is not None:  # the statics' own factorisation of this active set
                cho, AfH, Af = self.factor.cho, self.factor.AfH, self.factor.Af
            else:
                Af = A[:, free]
                AfH = Af * hinv
                cho, info = scipy.linalg.lapack.dpotrf(AfH @ Af.T, lower=1)
                if info != 0:
                    raise np.linalg.LinAlgError("Schur complement not positive definite")
            if nu is None:
                nu = -scipy.linalg.lapack.dpotrs(cho, Af @ x[free], lower=1)[0]
            r1 = -self.nu_dA(nu)[:, free]  # (nc, nf)
            dnu = scipy.linalg.lapack.dpotrs(cho, (r1 @ AfH.T - r2).T, lower=1)[0]  # (rows, nc)
            dxf = (r1 - dnu.T @ Af) * hinv  # (nc, nf)
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            if nu is None:
                nu = self.multipliers()
            Af = A[:, free]
            r1 = -self.nu_dA(nu)[:, free]
            K = np.zeros((nf + ne, nf + ne))
            K[:nf, :nf] = np.diag(h[free])
            K[:nf, nf:] = Af.T
            K[nf:, :nf] = Af
            sol = np.linalg.lstsq(K, np.concatenate([r1.T, r2.T]), rcond=None)[0]
            dxf = sol[:nf].T
        dx = np.zeros((len(x), len(self.coords)))
        dx[free] = dxf.T
        dx[fixed] = dxX.T
        return dx


# ---------------------------------------------------------------------- compiled active-set solve
# Why by hand: daqp (the solver of record, and the fallback of every attempt here) spends most of a
# warm solve on its setup (a factorisation of the whole Hessian and of the constraint products),
# ≈ 100–250 µs, where the optimum along a path of postures is the last active set, or that set
# with one or two bounds changed. This kernel only checks and corrects such a guess: a solution
# is returned only when it meets the QP's KKT conditions (sufficient for this strictly convex
# problem, so it is the optimum daqp would reach), else the caller asks daqp.

def _cholesky(S, L):
    """L Lᵀ = S (lower L written into L, its upper part zeroed); False when S is not positive definite."""
    n = S.shape[0]
    for j in range(n):
        for i in range(j):
            L[i, j] = 0.0
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            v = S[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / d
    return True


def _cholesky_solve(L, r):
    """y with L Lᵀ y = r."""
    n = L.shape[0]
    y = r.copy()
    for i in range(n):
        v = y[i]
        for k in range(i):
            v -= L[i, k] * y[k]
        y[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = y[i]
        for k in range(i + 1, n):
            v -= L[k, i] * y[k]
        y[i] = v / L[i, i]
    return y


def _active_set_kernel(A, b, lower, upper, h, fixed0, at_lo0, tol, corrections):
    """min ½ Σ h x² s.t. A x = b, lower ≤ x ≤ upper, from a guess of the bounds that are active
    (`fixed0`, at the lower one where `at_lo0`). On a fixed set the problem is equality-
    constrained: x_F = −H_F⁻¹ A_Fᵀ ν with S ν = −(b − A_X x_X), S = A_F H_F⁻¹ A_Fᵀ (Cholesky),
    refined twice on A x = b. The KKT conditions — free unknowns inside their bounds, fixed
    ones' multipliers of the right sign, both with the relative margin `tol` — decide; where they
    fail, every crossed bound is fixed and every wrong-sign one freed, and the set is tried again
    (at most `corrections` times). Returns (corrections used, or −1 for none found; x; ν; the
    fixed set; g = H x + Aᵀν; the Cholesky factor; A_F H_F⁻¹; A_F)."""
    ne, nx = A.shape
    fixed = fixed0.copy()
    at_lo = at_lo0.copy()
    x = np.zeros(nx)
    nu = np.zeros(ne)
    g = np.zeros(nx)
    L = np.zeros((ne, ne))
    for it in range(corrections + 1):
        nf = 0
        for k in range(nx):
            if not fixed[k]:
                nf += 1
        free = np.empty(nf, np.int64)
        Af = np.empty((ne, nf))
        AfH = np.empty((ne, nf))
        r = b.copy()
        j = 0
        ok = True
        for k in range(nx):
            if fixed[k]:
                v = lower[k] if at_lo[k] else upper[k]
                if not np.isfinite(v):
                    ok = False
                    break
                x[k] = v
                for e in range(ne):
                    r[e] -= A[e, k] * v
            else:
                free[j] = k
                hi = 1.0 / h[k]
                for e in range(ne):
                    Af[e, j] = A[e, k]
                    AfH[e, j] = A[e, k] * hi
                j += 1
        if not ok:
            return -1, x, nu, fixed, g, L, AfH, Af
        S = AfH @ Af.T
        if not _cholesky(S, L):
            return -1, x, nu, fixed, g, L, AfH, Af
        nu = -_cholesky_solve(L, r)
        xf = -(AfH.T @ nu)
        for j in range(nf):
            x[free[j]] = xf[j]
        for _ in range(2):  # iterative refinement: the normal equations lose digits
            e = b - A @ x
            dnu = -_cholesky_solve(L, e)
            nu += dnu
            dx = AfH.T @ dnu
            for j in range(nf):
                x[free[j]] -= dx[j]
        g = h * x + A.T @ nu
        gmax = 1.0
        for k in range(nx):
            if abs(g[k]) > gmax:
                gmax = abs(g[k])
        scale = tol * gmax
        changed = False
        new_fixed = fixed.copy()
        new_lo = at_lo.copy()
        for k in range(nx):
            if fixed[k]:
                if (at_lo[k] and g[k] < scale) or (not at_lo[k] and g[k] > -scale):
                    new_fixed[k] = False  # wrong-sign multiplier: the bound lets go
                    changed = True
            else:
                lo, up = lower[k], upper[k]
                if np.isfinite(lo) and x[k] - lo < tol * max(1.0, abs(lo)):
                    new_fixed[k] = True
                    new_lo[k] = True
                    changed = True
                elif np.isfinite(up) and up - x[k] < tol * max(1.0, abs(up)):
                    new_fixed[k] = True
                    new_lo[k] = False
                    changed = True
        if not changed:
            return it, x, nu, fixed, g, L, AfH, Af
        fixed = new_fixed
        at_lo = new_lo
    return -1, x, nu, fixed, g, L, AfH, Af


def _equilibrium_kernel(B, J, idx, D):
    """[B | J_iᵀ D for the points idx] (n, m + 4 k), each pyramid column summed over the three axes
    in order, as numpy's stacked product `(J[idx].transpose(2, 0, 1) @ D)` does (its operand is
    not contiguous, so numpy loops without BLAS)."""
    n, m = B.shape
    k = idx.shape[0]
    out = np.empty((n, m + 4 * k))
    for a in range(n):
        for i in range(m):
            out[a, i] = B[a, i]
        for p in range(k):
            r = idx[p]
            for e in range(4):
                acc = 0.0
                for c in range(3):
                    acc += J[r, c, a] * D[c, e]
                out[a, m + 4 * p + e] = acc
    return out


def _warm_kernel(A, b, lower, upper, h, sense, nx, tol, corrections, D, nm, kp):
    """`_active_set_kernel` from the warm sense (daqp's codes) and, when it finds the optimum,
    what `Statics.solve` reports of it, computed as solve's array code does: (corrections used
    or −1; x; λ in daqp's layout; the fixed set; at the lower / upper bound; the new warm sense;
    the Cholesky factor; A_F H_F⁻¹; A_F; max |A x − b|; the cost ½ Σ h x²; the point forces
    β D^T of the kp points with pyramid columns after the nm muscles)."""
    fixed0 = np.empty(nx, np.bool_)
    lo0 = np.empty(nx, np.bool_)
    for k in range(nx):
        fixed0[k] = (sense[k] & 1) != 0  # _ACTIVE
        lo0[k] = fixed0[k] and (sense[k] & 2) != 0  # _LOWER
    changes, x, nu, fixed, g, L, AfH, Af = _active_set_kernel(A, b, lower, upper, h, fixed0, lo0, tol, corrections)
    ns = sense.shape[0]
    ne = A.shape[0]
    at_lo = np.zeros(nx, np.bool_)
    at_up = np.zeros(nx, np.bool_)
    lam = np.zeros(ns)
    new_sense = sense.copy()
    if changes < 0:
        return changes, x, lam, fixed, at_lo, at_up, new_sense, L, AfH, Af, 0.0, 0.0, np.zeros((kp, 3))
    for k in range(nx):
        if fixed[k]:
            lam[k] = -g[k]
            at_lo[k] = x[k] == lower[k]
            at_up[k] = not at_lo[k]
        new_sense[k] = 3 if at_lo[k] else (1 if at_up[k] else 0)  # _ACTIVE | _LOWER, _ACTIVE, free
    for e in range(ne):
        lam[nx + e] = nu[e]
    residual = np.max(np.abs(np.dot(A, x) - b))
    cost = 0.5 * np.dot(h, x * x)
    F = np.dot(x[nm:nm + 4 * kp].reshape((kp, 4)), D.T)
    return changes, x, lam, fixed, at_lo, at_up, new_sense, L, AfH, Af, residual, cost, F


# ---------------------------------------------------------------------- compiled ∂x/∂θ
# Why by hand: `ProblemDerivatives.solve_kkt_numpy` is ≈ 40 small array operations (the Hessian
# contractions, their scatter into the coordinates' columns, the fixed/free splits), each ≈ 1 µs of
# numpy's call overhead on matrices of 20 × 120. The KKT solve is ill-conditioned (cond S ≈ 1e7), so
# a kernel that only computes the same quantities (an earlier version summed in another order, used
# its own triangular solves and divided where the arrays multiply by 1/h) changes ∂f/∂θ by ≈ 1e-9
# relative, enough to change the IK's path. This one repeats the array version operation for
# operation: the Hessian sums in `MuscleHessians.weighted`'s order (numpy's bincount adds in the
# order of the flattened blocks), every matrix product as the same BLAS call numpy makes (numba's
# products call BLAS too; same routine, same transposition, same shapes), the Cholesky solves
# through LAPACK's dpotrs as scipy calls it, and the same elementwise expressions. Whether this
# gives the arrays' bits is checked at the first use in a process (`_kernel_agrees`): two BLAS
# builds could differ, and then the array version is used.

def _kkt_kernel(blocks, mcoords, n, x, nu, K, Z, Dfr, coords, fixed, db, dbound, A, h, AfH, Af, L, out):
    """∂x/∂θ of the active system into out (nx, n) at the columns `coords`, as
    `ProblemDerivatives.solve_kkt_numpy` computes it with a factor (cho, A_F H_F⁻¹, A_F) and the
    multipliers ν given: muscle Hessian blocks (over `mcoords`, padded with n), the force
    stiffness K = Σ F_p·∂J_p/∂θ and the contraction Z = Σ ν_a ∂J_p[:, a]/∂θ (k', 3, n) of the
    points with pyramid columns (K, Z empty without them). False if dpotrs refused its arguments."""
    nm, Dm = mcoords.shape
    nc = coords.shape[0]
    nx = x.shape[0]
    nr = A.shape[0]
    kp = Z.shape[0]
    nfree = 0
    for k in range(nx):
        if not fixed[k]:
            nfree += 1
    nfix = nx - nfree
    fidx = np.empty(nfree, np.int64)
    xidx = np.empty(nfix, np.int64)
    i_f = 0
    i_x = 0
    for k in range(nx):
        if fixed[k]:
            xidx[i_x] = k
            i_x += 1
        else:
            fidx[i_f] = k
            i_f += 1
    # r2 = db − ∂A/∂θ·x − ∂x_X/∂θ A_Xᵀ (`dA_x`): Hv = Σ_i x_i ∂²L_i − K
    Hv = np.zeros((n + 1, n + 1))
    for i in range(nm):
        xi = x[i]
        for s in range(Dm):
            a = mcoords[i, s]
            for t in range(Dm):
                Hv[a, mcoords[i, t]] += xi * blocks[i, s, t]
    # numpy's `a[:, mask]` is Fortran-ordered, and the layout decides BLAS's transposition flags
    dxX = np.empty((nfix, nc)).T
    AX = np.empty((nfix, nr)).T
    for q in range(nfix):
        k = xidx[q]
        for j in range(nc):
            dxX[j, q] = dbound[j, k]
        for e in range(nr):
            AX[e, q] = A[e, k]
    if nfix > 0:
        G = np.dot(dxX, AX.T)
    else:
        G = np.zeros((nc, nr))
    r2 = np.empty((nc, nr))
    for j in range(nc):
        c = coords[j]
        for a in range(nr):
            dax = 0.0
            if a < n:
                hv = Hv[a, c]
                if kp > 0:
                    hv = hv - K[a, c]
                dax = -hv
            r2[j, a] = (db[j, a] - dax) - G[j, a]
    # r1 = −νᵀ∂A/∂θ on the free unknowns (`nu_dA`): muscles ∂²L_i ν (one matrix-vector product
    # each, `MuscleHessians.apply`), pyramid columns −(Z D)
    jof = np.full(n + 1, -1, np.int64)
    for j in range(nc):
        jof[coords[j]] = j
    nup = np.zeros(n + 1)
    for a in range(n):
        nup[a] = nu[a]
    r1 = np.zeros((nfree, nc)).T  # Fortran-ordered, as `nu_dA(ν)[:, free]`
    vi = np.empty(Dm)
    y = np.empty(Dm)
    # the BLAS call numba's np.dot(blocks[k], vi) makes, without its allocation and checks
    trans = np.array([116], np.int8)  # "t": blocks[k] is C-ordered
    dD = np.array([Dm], np.int32)
    inc = np.ones(1, np.int32)
    one = np.ones(1)
    zero = np.zeros(1)
    for f in range(nfree):
        k = fidx[f]
        if k < nm:
            for t in range(Dm):
                vi[t] = nup[mcoords[k, t]]
            _dgemv(trans.ctypes, dD.ctypes, dD.ctypes, one.ctypes, blocks[k].ctypes, dD.ctypes, vi.ctypes, inc.ctypes,
                zero.ctypes, y.ctypes, inc.ctypes)
            for s in range(Dm):
                a = mcoords[k, s]
                if a < n and jof[a] >= 0:
                    r1[jof[a], f] = y[s]
        elif k >= nm + 4 * kp:
            for j in range(nc):
                r1[j, f] = -0.0
    if kp > 0:
        Zc = np.empty((nc * kp, 3))
        for j in range(nc):
            c = coords[j]
            for p in range(kp):
                for e in range(3):
                    Zc[j * kp + p, e] = Z[p, e, c]
        P = np.dot(Zc, Dfr)  # (nc·k', 4)
        for f in range(nfree):
            k = fidx[f]
            if nm <= k < nm + 4 * kp:
                p = (k - nm) // 4
                e = (k - nm) % 4
                for j in range(nc):
                    r1[j, f] = -P[j * kp + p, e]
    # dν = S⁻¹ (r1 (A_F H_F⁻¹)ᵀ − r2)ᵀ: B holds its transpose, Fortran's (rows, nc) layout
    T = np.dot(r1, AfH.T)
    B = np.empty((nc, nr))
    for j in range(nc):
        for e in range(nr):
            B[j, e] = T[j, e] - r2[j, e]
    Lf = np.asfortranarray(L)
    uplo = np.array([76], np.int8)  # "L"
    dims = np.array([nr, nc], np.int32)
    info = np.zeros(1, np.int32)
    _dpotrs(uplo.ctypes, dims[0:].ctypes, dims[1:].ctypes, Lf.ctypes, dims[0:].ctypes, B.ctypes, dims[0:].ctypes,
            info.ctypes)
    if info[0] != 0:
        return False
    M = np.dot(B, Af)  # dνᵀ A_F
    for f in range(nfree):
        k = fidx[f]
        hinv = 1.0 / h[k]
        for j in range(nc):
            out[k, coords[j]] = (r1[j, f] - M[j, f]) * hinv
    for q in range(nfix):
        k = xidx[q]
        for j in range(nc):
            out[k, coords[j]] = dxX[j, q]
    return True


def _kkt_with_terms(blocks, mcoords, n, x, nu_in, Dfr, coords, fixed, db, dbound, A, h, AfH, Af, L, cdof, J, pts,
                    pairs, mutual, col, G, curvature, out):
    """`_kkt_kernel` after what `ProblemDerivatives._solve_kkt_compiled` hands it, computed as its
    array code did: ν = −S⁻¹ A_F x_F (unless given, `nu_in` non-empty), the point forces β Dᵀ,
    and through muscleik.kinematics' compiled contractions (over the dofs: cdof, J, the ancestor
    pairs, each dof's coordinate col, G, curvature) their stiffness K and the contraction Z.
    0, or 2 if LAPACK refused its arguments."""
    nx = x.shape[0]
    nr = A.shape[0]
    if nu_in.shape[0] == 0:
        nfree = 0
        for k in range(nx):
            if not fixed[k]:
                nfree += 1
        xf = np.empty(nfree)
        j = 0
        for k in range(nx):
            if not fixed[k]:
                xf[j] = x[k]
                j += 1
        r = np.dot(Af, xf)
        Lf = np.asfortranarray(L)
        uplo = np.array([76], np.int8)  # "L"
        dims = np.array([nr, 1], np.int32)
        info = np.zeros(1, np.int32)
        _dpotrs(uplo.ctypes, dims[0:].ctypes, dims[1:].ctypes, Lf.ctypes, dims[0:].ctypes, r.ctypes,
                dims[0:].ctypes, info.ctypes)
        if info[0] != 0:
            return 2
        nu = -r
    else:
        nu = nu_in
    nm = mcoords.shape[0]
    kp = pts.shape[0]
    nG = G.shape[1]
    K = np.zeros((nG, nG))
    Z = np.zeros((kp, 3, nG))
    if kp > 0:
        F = np.dot(x[nm:nm + 4 * kp].reshape((kp, 4)), Dfr.T)
        _force_kernel(cdof, J, pts, F, pairs, mutual, col, G, curvature, K)
        _contracted_kernel(cdof, J, pts, nu[:n], pairs, mutual, col, G, curvature, Z)
    if not _kkt_kernel(blocks, mcoords, n, x, nu, K, Z, Dfr, coords, fixed, db, dbound, A, h, AfH, Af, L, out):
        return 2
    return 0


def _gravity_and_bound_terms(cdof, com_offset, dof_mass, g, J, n_contacts, load_wrench, pairs, mutual, col, G,
                             curvature, coords, at_lower, df_min, df_max, B, db, dbound):
    """db[:, :n] = −(∂τ_g/∂θ)[:, coords]ᵀ (muscleik.kinematics' compiled gravity stiffness) and
    dbound[:, :m] = f_bound'(L)·(−B[coords]) with the bound each muscle is at, as the array code
    of `Statics._analytic_derivatives` writes them."""
    n = G.shape[1]
    S = np.zeros((n, n))
    _gravity_kernel(cdof, com_offset, dof_mass, g, J, n_contacts, load_wrench, pairs, mutual, col, G, curvature, S)
    m = df_min.shape[0]
    for j in range(coords.shape[0]):
        c = coords[j]
        for a in range(n):
            db[j, a] = -S[a, c]
        for i in range(m):
            w = df_min[i] if at_lower[i] else df_max[i]
            dbound[j, i] = w * -B[c, i]


def _kkt_solve(blocks, mcoords, n, x, nu_in, Dfr, coords, fixed, db, dbound, A, h, AfH, Af, L, cdof, J, pts,
               pairs, mutual, col, G, curvature, out):
    """`_kkt_with_terms`, first factoring S = A_F H_F⁻¹ A_Fᵀ as `solve_kkt_numpy` does when no
    factor is given (AfH empty): A_F and A_F H_F⁻¹ Fortran-ordered like numpy's a[:, mask], the
    product by BLAS, the Cholesky factor by LAPACK's dpotrf. 1 if S is not positive definite."""
    nr, nx = A.shape
    if AfH.shape[0] == 0 and nr > 0:
        nfree = 0
        for k in range(nx):
            if not fixed[k]:
                nfree += 1
        Af2 = np.empty((nfree, nr)).T
        AfH2 = np.empty((nfree, nr)).T
        j = 0
        for k in range(nx):
            if not fixed[k]:
                hinv = 1.0 / h[k]
                for e in range(nr):
                    Af2[e, j] = A[e, k]
                    AfH2[e, j] = A[e, k] * hinv
                j += 1
        L2 = np.asfortranarray(np.dot(AfH2, Af2.T))
        uplo = np.array([76], np.int8)  # "L"
        dims = np.array([nr], np.int32)
        info = np.zeros(1, np.int32)
        _dpotrf(uplo.ctypes, dims.ctypes, L2.ctypes, dims.ctypes, info.ctypes)
        if info[0] != 0:
            return 1
        return _kkt_with_terms(blocks, mcoords, n, x, nu_in, Dfr, coords, fixed, db, dbound, A, h, AfH2, Af2, L2,
                               cdof, J, pts, pairs, mutual, col, G, curvature, out)
    return _kkt_with_terms(blocks, mcoords, n, x, nu_in, Dfr, coords, fixed, db, dbound, A, h, AfH, Af, L,
                           cdof, J, pts, pairs, mutual, col, G, curvature, out)


def _contiguous(a: np.ndarray) -> bool:
    return a.flags.c_contiguous or a.flags.f_contiguous


def _kernel_agrees(what: str, compiled: np.ndarray, arrays: np.ndarray) -> bool:
    """A kernel's first result in a process against its array version, bit for bit (warns if not)."""
    if np.array_equal(compiled, arrays):
        return True
    import warnings
    d = float(np.abs(compiled - arrays).max() / max(np.abs(arrays).max(), 1e-300))
    warnings.warn(f"the compiled {what} differs from the array version by {d:.1e} relative (the BLAS numba "
                  "calls is not numpy's?): using the array version", RuntimeWarning, stacklevel=4)
    return False


_KKT_KERNEL_OK = None if numba is not None else False  # None: not checked yet in this process
_EQUILIBRIUM_KERNEL_OK = None if numba is not None else False  # the same for `_equilibrium_kernel`
_EMPTY1 = np.zeros(0)
_EMPTY2 = np.zeros((0, 0))
if numba is not None:
    # LAPACK's dpotrs (the routine scipy.linalg.lapack.dpotrs wraps) and BLAS's dgemv (the one
    # numba's np.dot calls), linked by symbol name like numba's own BLAS calls, so that the
    # kernel stays in numba's cache (a function pointer would be compiled in as a constant).
    import llvmlite.binding
    from numba.extending import get_cython_function_address
    llvmlite.binding.add_symbol("muscleik_dpotrs", get_cython_function_address("scipy.linalg.cython_lapack", "dpotrs"))
    llvmlite.binding.add_symbol("muscleik_dgemv", get_cython_function_address("scipy.linalg.cython_blas", "dgemv"))
    llvmlite.binding.add_symbol("muscleik_dpotrf", get_cython_function_address("scipy.linalg.cython_lapack", "dpotrf"))
    _dpotrs = numba.types.ExternalFunction("muscleik_dpotrs", numba.types.void(*[numba.types.voidptr] * 8))
    _dgemv = numba.types.ExternalFunction("muscleik_dgemv", numba.types.void(*[numba.types.voidptr] * 11))
    _dpotrf = numba.types.ExternalFunction("muscleik_dpotrf", numba.types.void(*[numba.types.voidptr] * 5))
    _cholesky = numba.njit(cache=True)(_cholesky)
    _cholesky_solve = numba.njit(cache=True)(_cholesky_solve)
    _active_set_kernel = numba.njit(cache=True)(_active_set_kernel)
    _warm_kernel = numba.njit(cache=True)(_warm_kernel)
    _equilibrium_kernel = numba.njit(cache=True)(_equilibrium_kernel)
    _kkt_kernel = numba.njit(cache=True)(_kkt_kernel)
    _kkt_with_terms = numba.njit(cache=True)(_kkt_with_terms)
    _kkt_solve = numba.njit(cache=True)(_kkt_solve)
    _gravity_and_bound_terms = numba.njit(cache=True)(_gravity_and_bound_terms)


class Statics:
    """Static optimisation on a `Model`; keeps the last active set to warm-start the next solve."""

    def __init__(self, model: Model, ground: str = "contact", *, contact_weight: float = 1e-4,
                 friction: float = FRICTION, heel_pad: float = 0.0, pad_stiffness: float = 2e5,
                 heel_spring: float = 0.0):
        if ground not in GROUND_MODELS:
            raise ValueError(f"unknown ground model {ground!r}; choose one of {', '.join(GROUND_MODELS)}")
        self.model = model
        self.ground = ground
        self.contact_weight = contact_weight
        self.D = pyramid_basis(friction)
        # Compliant heel pad (contact model only): a heel point within `heel_pad` metres of the
        # floor can carry a normal force up to pad_stiffness·(heel_pad − z), so the heel unloads
        # gradually as it rises instead of dropping out of the contact set at once.
        if heel_pad < 0 or (heel_pad > 0 and ground != "contact"):
            raise ValueError("heel_pad must be ≥ 0 m and needs the contact ground model")
        self.heel_pad = heel_pad
        self.pad_stiffness = pad_stiffness
        # Heel spring (contact model only): the heel points are not force unknowns; each pushes
        # up with heel_spring·(heel_pad − z) while z < heel_pad, like a preloaded fat pad whose
        # force is set by the posture. The heel then unloads smoothly as it rises and the force
        # change that causes is part of ∂f/∂θ.
        if heel_spring < 0 or (heel_spring > 0 and heel_pad <= 0):
            raise ValueError("heel_spring must be ≥ 0 N/m and needs heel_pad > 0 m")
        self.heel_spring = heel_spring
        self._is_heel = np.array([c.kind == "heel" for c in model.contacts], bool)
        self._warm: tuple | None = None  # (key, sense)
        self._H = None  # ((nx, nm), diagonal, dense) of the last problem size
        self._daqp_models: dict = {}  # (unknowns, rows) -> (daqp workspace, its Hessian diagonal, the Hessian array)
        self._daqp_stale: dict = {}  # (unknowns, rows) -> workspace failures in a row that a fresh solve rescued
        self._daqp_workspace_failed = None
        self.active_set_corrections = -1  # corrections the last solve's active-set kernel made (−1: not solved by it)
        self._bounds_cache: dict = {}  # pyramid weights -> their (lower, upper) bounds
        self._no_ineq: dict = {}  # unknowns -> (C, d) without rows
        self._all_rows = np.arange(model.n)
        self._pyramid_points = None  # (contact mask of the last result, its points with pyramid columns)
        self._all_rows.setflags(write=False)
        self._setup_branches()

    # ------------------------------------------------------------------ problem data
    def contact_mask(self, st: State, tol: float = CONTACT_TOL) -> np.ndarray:
        """Points that may carry force: on the floor (within `tol`), heels within the pad."""
        z = st.contact_pos[:, 2]
        mask = z <= tol
        if self.heel_pad > 0:
            mask |= self._is_heel & (z < self.heel_pad)
        return mask

    def heel_spring_forces(self, st: State) -> np.ndarray:
        """(k, 3) heel-spring forces (zero for the other points and when the spring is off)."""
        F = np.zeros((len(self.model.contacts), 3))
        if self.heel_spring > 0:
            z = st.contact_pos[:, 2]
            F[:, 2] = np.where(self._is_heel, self.heel_spring * np.maximum(0.0, self.heel_pad - z), 0.0)
        return F

    def prescribed_contact_forces(self, st: State, mask: np.ndarray) -> np.ndarray:
        """Ground force per point for the `prescribed` model: weight split by the lever rule.

        Each foot's vertical force acts at the centre of pressure under the COM (fore-aft),
        clipped to the foot's points in contact; it is shared between the foot's rearmost and
        frontmost contact pairs by linear interpolation, so resultant and moment are those of
        the force at the centre of pressure.
        """
        m = self.model
        W = st.total_mass * GRAVITY
        k = len(m.contacts)
        forces = np.zeros((k, 3))
        feet = {}
        for s in SIDES:
            idx = np.array([i for i, c in enumerate(m.contacts) if c.side == s and mask[i]], dtype=int)
            if idx.size:
                feet[s] = idx
        if not feet:
            return forces
        if len(feet) == 2:
            yr = st.contact_pos[feet["r"], 1].mean()
            yl = st.contact_pos[feet["l"], 1].mean()
            share_l = np.clip((st.com[1] - yr) / (yl - yr), 0.0, 1.0) if abs(yl - yr) > 1e-9 else 0.5
            shares = {"l": share_l, "r": 1.0 - share_l}
        else:
            shares = {s: 1.0 for s in feet}
        for s, idx in feet.items():
            xs = st.contact_pos[idx, 0]
            x_cop = np.clip(st.com[0], xs.min(), xs.max())
            rear = idx[np.isclose(xs, xs.min(), atol=0.02)]
            front = idx[np.isclose(xs, xs.max(), atol=0.02)]
            xr, xf = st.contact_pos[rear, 0].mean(), st.contact_pos[front, 0].mean()
            a = 0.0 if xf - xr < 1e-9 else (x_cop - xr) / (xf - xr)
            Fz = W * shares[s]
            forces[rear, 2] += (1 - a) * Fz / len(rear)
            forces[front, 2] += a * Fz / len(front)
        return forces

    def problem(self, st: State, mask: np.ndarray, demand: np.ndarray | None = None,
                residual_weight: tuple | None = None):
        """(A, b, lower, upper, rows, n_muscles) of the QP at state `st` with contact `mask`.

        `self._ineq(st, mask)` gives the extra inequality rows C x ≤ d (heel pad capacity).
        `demand` (n,) M q̈ + c adds to the right-hand side (B f + J_cᵀλ [+ r] = demand − τ_g);
        `residual_weight` appends the six root residual unknowns r (free, last columns) whose
        rows are the root's (contact ground model only).
        """
        return self._problem(st, mask, demand, residual_weight)[:6]

    def _problem(self, st: State, mask: np.ndarray, demand: np.ndarray | None = None,
                 residual_weight: tuple | None = None):
        """`problem` and the contact points with pyramid columns (None for the prescribed ground)."""
        m = self.model
        idx = None
        nm = len(m.muscle_names)
        if self.ground == "contact":
            if self.heel_spring > 0:
                mask = mask & ~self._is_heel
            idx = np.flatnonzero(mask)
            # Columns of point i: J_iᵀ D (its four pyramid edges), all points at once.
            A = self._equilibrium_matrix(st, idx)
            b = st.tau_required.copy()
            if self.heel_spring > 0:
                b -= np.einsum("kin,ki->n", st.J_contact, self.heel_spring_forces(st))
            zeros, infs = self._pyramid_bounds(4 * idx.size)
            lower = np.concatenate((st.f_min, zeros))
            upper = np.concatenate((st.f_max, infs))
            rows = self._all_rows
            if demand is not None:
                b = b + demand
            if residual_weight is not None:
                R = np.zeros((m.n, m.n_root))
                R[: m.n_root] = np.eye(m.n_root)
                A = np.hstack([A, R])
                lower = np.concatenate([lower, np.full(m.n_root, -np.inf)])
                upper = np.concatenate([upper, np.full(m.n_root, np.inf)])
        else:
            if residual_weight is not None:
                raise ValueError("root residuals need the contact ground model (prescribed solves the joint rows only)")
            F = self.prescribed_contact_forces(st, mask)
            tau_c = np.einsum("kin,ki->n", st.J_contact, F)
            rows = np.arange(m.n_root, m.n)
            A = st.B[rows]
            b = (st.tau_required - tau_c + (0.0 if demand is None else demand))[rows]
            lower, upper = st.f_min.copy(), st.f_max.copy()
        return A, b, lower, upper, rows, nm, idx

    def _equilibrium_matrix(self, st: State, idx: np.ndarray) -> np.ndarray:
        """[B | J_iᵀ D for the points idx] (n, m + 4 k). Compiled (`_equilibrium_kernel`) where it is
        checked to give the bits of the array expression, which is its reference."""
        global _EQUILIBRIUM_KERNEL_OK
        if _EQUILIBRIUM_KERNEL_OK is not False:
            A = _equilibrium_kernel(st.B, st.J_contact, idx.astype(np.int64, copy=False), self.D)
            if _EQUILIBRIUM_KERNEL_OK is True:
                return A
            arrays = self._equilibrium_matrix_numpy(st, idx)
            _EQUILIBRIUM_KERNEL_OK = _kernel_agrees("equilibrium matrix", A, arrays)
            return A if _EQUILIBRIUM_KERNEL_OK else arrays
        return self._equilibrium_matrix_numpy(st, idx)

    def _equilibrium_matrix_numpy(self, st: State, idx: np.ndarray) -> np.ndarray:
        Jc = (st.J_contact[idx].transpose(2, 0, 1) @ self.D).reshape(self.model.n, 4 * idx.size)
        return np.concatenate((st.B, Jc), axis=1)

    def _pyramid_bounds(self, nb: int):
        """(0, ∞) bounds of nb pyramid weights, kept per count (read only)."""
        out = self._bounds_cache.get(nb)
        if out is None:
            out = self._bounds_cache[nb] = (np.zeros(nb), np.full(nb, np.inf))
            for a in out:
                a.setflags(write=False)
        return out

    def _ineq(self, st: State, mask: np.ndarray, nx: int, nm: int):
        """Heel-pad capacity rows: Σ β (the normal force) of a heel point ≤ k·(pad − z)."""
        if self.heel_pad <= 0 or self.ground != "contact" or self.heel_spring > 0:
            out = self._no_ineq.get(nx)
            if out is None:
                out = self._no_ineq[nx] = (np.zeros((0, nx)), np.zeros(0))
                for a in out:
                    a.setflags(write=False)
            return out
        idx = np.flatnonzero(mask)
        rows, rhs = [], []
        for j, i in enumerate(idx):
            if self._is_heel[i]:
                r = np.zeros(nx)
                r[nm + 4 * j: nm + 4 * j + 4] = 1.0
                rows.append(r)
                rhs.append(self.pad_stiffness * (self.heel_pad - st.contact_pos[i, 2]))
        if not rows:
            return np.zeros((0, nx)), np.zeros(0)
        return np.array(rows), np.array(rhs)

    def _hessian(self, nx: int, nm: int, residual_weight: tuple | None = None) -> np.ndarray:
        h = np.full(nx, self.contact_weight)
        h[:nm] = 1.0 / self.model.muscle_area**2
        if residual_weight is not None:  # cost Σ (r / w)²: w in N for forces, N·m for moments
            wf, wm = residual_weight
            h[nx - 6: nx - 3] = 1.0 / wf**2
            h[nx - 3:] = 1.0 / wm**2
        return h

    def _cost_weights(self, nx: int, nm: int, residual_weight: tuple | None = None) -> np.ndarray:
        """`_hessian`, the copy the last solve made when it is of this size (read only)."""
        if self._H is not None and self._H[0] == (nx, nm, residual_weight):
            return self._H[1]
        return self._hessian(nx, nm, residual_weight)

    def _residual_weights(self, residual_weight) -> tuple | None:
        if residual_weight is None:
            return None
        if not self.model.has_root:
            raise ValueError("root residuals need a model with a free root joint")
        w = np.atleast_1d(np.asarray(residual_weight, float))
        if w.size == 1:
            w = np.repeat(w, 2)
        if w.shape != (2,) or not np.all(np.isfinite(w)) or not np.all(w > 0):
            raise ValueError(f"residual_weight must be one or two positive numbers (N, N·m), got {residual_weight!r}")
        return (float(w[0]), float(w[1]))

    # ------------------------------------------------------------------ solve
    def solve(self, st: State, mask: np.ndarray | None = None, *, warm: bool = True,
              demand: np.ndarray | None = None, residual_weight=None) -> StaticsResult:
        """Static optimisation at `st`. `mask`: contact points allowed to carry force.

        Dynamic use (timed input): `demand` (n,) = M q̈ + c(q, q̇) in independent coordinates
        (`muscleik.dynamics`), so that B f + J_cᵀλ + r = demand − τ_gravity; `residual_weight`
        (w_F N, w_M N·m, or one number for both) adds six root residual unknowns r with cost
        Σ(r/w)² (OpenSim's residual actuators), reported as `residual_force`/`residual_moment`.
        None/None is the static problem, unchanged.
        """
        m = self.model
        t0 = time.perf_counter()
        self._daqp_workspace_failed = None
        if mask is None:
            mask = self.contact_mask(st)
        if demand is not None:
            demand = np.asarray(demand, float)
            if demand.shape != (m.n,) or not np.isfinite(demand).all():
                raise ValueError(f"demand must be {m.n} finite generalised forces (N, N·m), got shape {demand.shape}")
        rw = self._residual_weights(residual_weight)
        A, b, lower, upper, rows, nm, points = self._problem(st, mask, demand, rw)
        nx = A.shape[1]
        if self._H is None or self._H[0] != (nx, nm, rw):
            h = self._hessian(nx, nm, rw)
            self._H = ((nx, nm, rw), h, np.diag(h))
        h, H = self._H[1], self._H[2]
        C, dvec = self._ineq(st, mask, nx, nm)
        key = (self.ground, nx, mask.tobytes(), rw is not None)
        ne = A.shape[0]
        ns = nx + ne + len(dvec)
        last = self._warm
        if warm and last is not None and last[0] == key and len(last[1]) == ns:
            sense = last[1].copy()  # the last solve's sense: its equality rows are marked _EQ too
        else:
            sense = np.zeros(ns, dtype=np.int32)
            sense[nx:nx + ne] = _EQ
        bounds_ok = bool((lower <= upper + 1e-9).all()) and (not len(dvec) or bool((dvec >= -1e-9).all()))
        ok = False
        kkt = compiled = None
        self.active_set_corrections = -1
        nr = m.n_root if rw is not None else 0
        if warm and bounds_ok and sense[:nx].any() and self.ground == "contact":
            if numba is not None and not len(dvec):
                compiled = self._on_active_set_compiled(st.q, A, b, lower, upper, h, sense, nx, ne, nm,
                                                        (nx - nm - nr) // 4)
                if compiled is not None:
                    kkt, at_lo, at_up, new_sense, residual, cost, point_forces = compiled
            else:
                kkt = self._on_active_set(st.q, A, b, C, dvec, lower, upper, h, sense, nx, ne)
        if kkt is not None:
            x, lam = kkt.x, kkt.lam
            if compiled is None:
                residual = float(np.abs(A @ x - b).max())
            ok = True
        else:
            x, lam, residual, ok, flag = self._daqp_chain(A, b, C, dvec, lower, upper, h, H, sense, nx, ne,
                                                          bounds_ok, stop_at_infeasible=True)
            if not ok and flag == _DAQP_INFEASIBLE:
                # daqp's verdict is checked, not trusted: the least-squares relaxation finds the
                # shortfall of a truly infeasible problem; where it finds none, the whole chain runs.
                out = self._infeasible(st, mask, A, b, lower, upper, rows, nm, (time.perf_counter() - t0) * 1e3, flag)
                if out.infeasible_dofs:
                    self._warm = None
                    return out
                x, lam, residual, ok, flag = self._daqp_chain(A, b, C, dvec, lower, upper, h, H, sense, nx, ne,
                                                              bounds_ok)
        ms = (time.perf_counter() - t0) * 1e3
        if not ok:
            self._warm = None
            return self._infeasible(st, mask, A, b, lower, upper, rows, nm, ms, flag)
        if compiled is None:
            new_sense = sense.copy()
            tol = 1e-9
            fin_lo, fin_up = np.isfinite(lower), np.isfinite(upper)
            lo0, up0 = np.where(fin_lo, lower, 0.0), np.where(fin_up, upper, 0.0)
            at_lo = fin_lo & (np.abs(x - lo0) <= tol * np.maximum(1.0, np.abs(lo0)))
            at_up = fin_up & (np.abs(x - up0) <= tol * np.maximum(1.0, np.abs(up0))) & ~at_lo
            new_sense[:nx] = np.where(at_lo, _ACTIVE | _LOWER, np.where(at_up, _ACTIVE, 0))
            if len(dvec):
                new_sense[nx + ne:] = np.where(np.abs(C @ x - dvec) <= 1e-7 * np.maximum(1, np.abs(dvec)), _ACTIVE, 0)
            if kkt is not None and len(dvec) and not np.array_equal(new_sense, sense):
                kkt = None  # an unknown ended on its bound: the factorisation is not that of the result's active set
            if kkt is not None and not np.array_equal(kkt.fixed, at_lo | at_up):
                kkt = None
            cost = float(0.5 * (h @ (x * x)))
        # else: the kernel's own active set (its free unknowns inside their bounds by the margin,
        # its fixed ones exactly on them), whose factorisation is that of the result's
        self._warm = (key, new_sense)
        res_f = res_m = _ZERO3
        if rw is not None:
            Rroot = np.zeros(9)
            mujoco.mju_quat2Mat(Rroot, st.qpos[3:7])
            res_f = x[nx - 6: nx - 3].copy()
            res_m = Rroot.reshape(3, 3) @ x[nx - 3:]  # free-joint rotation rows are body-frame moments
        k = len(m.contacts)
        if self.ground == "contact":
            cf = np.zeros((k, 3))
            beta = x[nm:nx - nr].reshape(-1, 4)
            bmask = mask & ~self._is_heel if self.heel_spring > 0 else mask
            cf[bmask] = beta @ self.D.T if compiled is None else point_forces
            if self.heel_spring > 0:
                cf += self.heel_spring_forces(st)
            base_res = np.zeros(m.n_root)
        else:
            cf = self.prescribed_contact_forces(st, mask)
            tau_c = np.einsum("kin,ki->n", st.J_contact, cf)
            base_res = (st.B @ x[:nm] + tau_c - st.tau_required)[: m.n_root]
        mask = mask.copy()
        self._pyramid_points = (mask, points)  # for `problem_derivatives` of this result
        return StaticsResult(True, x[:nm].copy(), mask, cf, residual, base_res, self.ground, "optimal",
                             active_lower=at_lo[:nm], active_upper=at_up[:nm], solve_ms=ms,
                             cost=cost, residual_force=res_f, residual_moment=res_m,
                             x=x, multipliers=lam, sense=new_sense, demand=demand, residual_weight=rw,
                             system=(st.q, A, b, C, dvec), kkt=kkt)

    def _daqp_chain(self, A, b, C, dvec, lower, upper, h, H, sense, nx, ne, bounds_ok, stop_at_infeasible=False):
        """daqp's attempts on a problem the warm active set did not solve: (x, λ, residual, ok, flag).
        `stop_at_infeasible`: return at the first attempt that finds the problem infeasible (for
        the caller to check that verdict)."""
        if len(dvec):
            AC = np.vstack([A, C])
            bu = np.concatenate([upper, b, dvec])
            bl = np.concatenate([lower, b, np.full(len(dvec), -np.inf)])
        else:
            AC, bu, bl = A, np.concatenate([upper, b]), np.concatenate([lower, b])
        # Warm start first; then cold; then daqp's proximal-point iterations, which cope with the
        # near-degenerate problems (many contact edges) where the plain dual active set stalls;
        # last the same QP in unknowns scaled to unit cost (y = √h x), better conditioned when
        # the weights span many orders of magnitude (root residuals priced like 1 N actuators),
        # where the dual solver was seen to cycle on one exact instance and not on its neighbours.
        # The cold attempts run first with daqp's iteration limit cut to WORKSPACE_ITER_LIMIT, then
        # (only if all three stopped there or failed) again with daqp's own limit: a cycling attempt
        # (10⁴ iterations, ≈ 0.14 s; seen on whole stretches of a generated squat's dynamics, where
        # the proximal one also needed 6–10·10³ and the scaled one solved in < 300) costs a tenth,
        # and every problem the uncapped chain solves is still solved (the same strictly convex QP).
        # An uncapped attempt is made only where its capped twin stopped at the cap (daqp's
        # EXIT_ITERLIMIT): a capped attempt that ended otherwise (infeasible, cycling) would end
        # the same way again, iteration for iteration.
        # (The later attempts are made only when the warm one, which usually succeeds, did not.)
        def attempts():
            yield sense, {}, False, None
            cold = sense.copy()
            cold[:nx] = 0
            cold[nx + ne:] = 0
            capped = {"iter_limit": WORKSPACE_ITER_LIMIT}
            chain = ((cold, {}, False), (cold, {"eps_prox": 1e-6}, False), (cold, {}, True))
            for a, st_, sc_ in chain:
                yield a, {**st_, **capped}, sc_, None
            for k, (a, st_, sc_) in enumerate(chain):
                yield a, st_, sc_, k + 1

        x = lam = None
        residual, ok, flag = float("inf"), False, 0
        flags = []
        for attempt_sense, settings, scaled, twin in attempts():
            if twin is not None and flags[twin] != _DAQP_ITERLIMIT:
                continue
            flags.append(None)
            if scaled:
                sc = 1.0 / np.sqrt(h)
                y, fval, flag, info = daqp.solve(np.eye(nx), np.zeros(nx), AC * sc,
                                                 np.concatenate([upper / sc, bu[nx:]]),
                                                 np.concatenate([lower / sc, bl[nx:]]), attempt_sense.copy(), **settings)
                x = y * sc
            elif attempt_sense is sense and not settings:
                x, fval, flag, info = self._daqp_warm(H, AC, bu, bl, sense)
            else:
                x, fval, flag, info = daqp.solve(H, np.zeros(nx), AC, bu, bl, attempt_sense, **settings)
            flags[-1] = flag
            ok = flag == 1 and bounds_ok
            if ok:
                residual = float(np.abs(A @ x - b).max())
                scale = max(1.0, np.abs(b).max())
                viol = max(0.0, (lower - x).max(), (x - upper).max())
                if len(dvec):
                    viol = max(viol, (C @ x - dvec).max())
                ok = residual <= 1e-6 * scale and viol <= 1e-6 * max(1.0, np.abs(upper[np.isfinite(upper)]).max())
            if ok or not bounds_ok or (stop_at_infeasible and flag == _DAQP_INFEASIBLE):
                break
        if ok and self._daqp_workspace_failed is not None:
            key_ws = self._daqp_workspace_failed
            self._daqp_stale[key_ws] = self._daqp_stale.get(key_ws, 0) + 1
        if ok:
            lam = np.asarray(info["lam"])
        return x, lam, residual, ok, flag

    def _daqp_warm(self, H, AC, bu, bl, sense):
        """daqp on a workspace kept per problem size: the Hessian (the same diagonal for every
        posture with this contact set) is factored once, not at every solve."""
        key = (H.shape[0], AC.shape[0])
        if self._daqp_stale.get(key, 0) >= WORKSPACE_MAX_FAILURES:
            # a warm active set can cycle too (seen once on the same walk): capped as well
            return daqp.solve(H, np.zeros(H.shape[0]), AC, bu, bl, sense, iter_limit=WORKSPACE_ITER_LIMIT)
        model = self._daqp_models.get(key)
        if model is None or (model[2] is not H and not np.array_equal(model[1], np.diag(H))):
            d = daqp.Model()
            settings = dict(d.settings)
            settings["iter_limit"] = WORKSPACE_ITER_LIMIT
            d.settings = settings
            flag, _ = d.setup(H, np.zeros(H.shape[0]), AC, bu, bl, sense.copy())
            if flag < 0:
                return daqp.solve(H, np.zeros(H.shape[0]), AC, bu, bl, sense)
            self._daqp_models[key] = model = (d, np.diag(H).copy(), H)
        else:
            model[0].update(A=AC, bupper=bu, blower=bl, sense=sense.copy())
        out = model[0].solve()
        self._daqp_workspace_failed = key if out[2] != 1 else None
        if out[2] == 1:
            self._daqp_stale[key] = 0
        return out

    def _on_active_set(self, q, A, b, C, dvec, lower, upper, h, sense, nx, ne) -> "ActiveSetSolution | None":
        """The QP's solution if the warm-start active set (`sense`) is optimal, else None.

        With the unknowns at their bounds and the active inequality rows fixed, the QP is an
        equality-constrained least-norm problem: x_F = −H_F⁻¹ Ãᵀ_F ν with S ν = −(b̃ − Ã_X x_X),
        S = Ã_F H_F⁻¹ Ãᵀ_F (rows × rows, Cholesky). Its KKT conditions — the free unknowns
        within their bounds, the other inequality rows met, every bound's and active row's
        multiplier of the right sign — are sufficient for this convex QP, so when they hold
        (to `ACTIVE_SET_TOL`) this is the optimum the active-set solver would reach in one
        iteration, at a fraction of its setup cost (a dense factorisation of the whole
        Hessian). Along a path of postures the active set rarely changes from one to the next;
        when it does, or S is singular, daqp solves the problem."""
        act_lo = (sense[:nx] & _ACTIVE).astype(bool) & (sense[:nx] & _LOWER).astype(bool)
        fixed = (sense[:nx] & _ACTIVE).astype(bool)
        act = (sense[nx + ne:] & _ACTIVE).astype(bool)
        free = ~fixed
        xX = np.where(act_lo, lower, upper)[fixed]
        if not np.isfinite(xX).all():
            return None
        Aa = np.vstack([A, C[act]]) if act.any() else A
        ba = np.concatenate([b, dvec[act]]) if act.any() else b
        Af = Aa[:, free]
        hinv = 1.0 / h[free]
        AfH = Af * hinv
        cho, info = scipy.linalg.lapack.dpotrf(AfH @ Af.T, lower=1)
        if info != 0:
            return None
        r = ba - Aa[:, fixed] @ xX
        nu = -scipy.linalg.lapack.dpotrs(cho, r, lower=1)[0]
        x = np.empty(nx)
        x[free] = -(nu @ AfH)
        x[fixed] = xX
        # Two steps of iterative refinement on Ã x = b̃: the normal equations (S = Ã_F H_F⁻¹ Ã_Fᵀ)
        # lose digits, and without them the equilibrium was met only to ≈ 1e-9 relative (daqp:
        # 1e-16), enough to move the IK's squat cycle onto another branch.
        for _ in range(2):
            e = ba - Aa @ x
            dnu = -scipy.linalg.lapack.dpotrs(cho, e, lower=1)[0]
            nu = nu + dnu
            x[free] -= dnu @ AfH
        tol = ACTIVE_SET_TOL
        xf, lo, up = x[free], lower[free], upper[free]
        if ((lo - xf) > -tol * np.maximum(1.0, np.abs(lo))).any() or ((xf - up) > -tol * np.maximum(1.0, np.abs(up))).any():
            return None
        if len(dvec) and (~act).any():
            d_in = dvec[~act]
            if ((C[~act] @ x - d_in) > -tol * np.maximum(1.0, np.abs(d_in))).any():
                return None
        g = h * x + nu @ Aa  # at the optimum g + λ = 0 with λ ≤ 0 at a lower bound, ≥ 0 at an upper one
        gX = g[fixed]
        scale = tol * max(1.0, float(np.abs(g).max()))
        if (np.where(act_lo[fixed], -gX, gX) > -scale).any():
            return None
        ne_act = len(b)
        if (nu[ne_act:] < scale).any():
            return None
        lam = np.zeros(len(sense))
        lam[:nx][fixed] = -gX
        lam[nx:nx + ne] = nu[:ne]
        lam[nx + ne:][act] = nu[ne:]
        return ActiveSetSolution(q, x, lam, fixed, act, Aa, ba, cho, AfH, Af)

    def _on_active_set_compiled(self, q, A, b, lower, upper, h, sense, nx, ne, nm, kp):
        """`_on_active_set` as one compiled kernel (problems without inequality rows), which also
        corrects a warm active set that is not optimal (up to ACTIVE_SET_CORRECTIONS times, see
        `_active_set_kernel`). Every solution it returns meets the same KKT conditions with the
        same margins, so it is the QP's unique optimum; None hands the problem to daqp. Else
        (solution, at lower bound, at upper bound, new warm sense, residual, cost, forces of the
        kp points with pyramid columns), computed in the kernel as `solve` would from the solution.
        `active_set_corrections` says how many corrections the last accepted solve took."""
        out = _warm_kernel(A, b, lower, upper, h, sense, nx, ACTIVE_SET_TOL, ACTIVE_SET_CORRECTIONS, self.D, nm, kp)
        changes, x, lam, fixed, at_lo, at_up, new_sense, L, AfH, Af, residual, cost, F = out
        if changes < 0:
            return None
        self.active_set_corrections = int(changes)
        return ActiveSetSolution(q, x, lam, fixed, _NO_ROWS, A, b, L, AfH, Af), at_lo, at_up, new_sense, residual, cost, F

    def _infeasible(self, st, mask, A, b, lower, upper, rows, nm, ms, flag) -> StaticsResult:
        """Least-squares relaxation: which DOFs the muscles (and ground) cannot hold, by how much."""
        m = self.model
        nx = A.shape[1]
        ne = A.shape[0]
        lo = np.minimum(lower, upper)
        # Unknowns [x, s]: A x + s = b, minimise ‖s‖² (dominant) + tiny regularisation of x.
        H = np.diag(np.concatenate([np.full(nx, 1e-8), np.full(ne, 1.0)]))
        Aa = np.hstack([A, np.eye(ne)])
        sense = np.zeros(nx + ne + ne, dtype=np.int32)
        sense[nx + ne:] = _EQ
        bu = np.concatenate([upper, np.full(ne, np.inf), b])
        bl = np.concatenate([lo, np.full(ne, -np.inf), b])
        z, _, flag2, _ = daqp.solve(H, np.zeros(nx + ne), Aa, bu, bl, sense)
        dofs = []
        if flag2 == 1:
            s = z[nx:]
            tol = 1e-6 * max(1.0, np.abs(b).max())
            for r, v in zip(rows, s):
                if abs(v) > tol:
                    dofs.append((m.coord_names[r], float(v)))
            forces = np.clip(z[:nm], lo[:nm], upper[:nm])
        else:
            forces = np.clip(np.zeros(nm), lo[:nm], upper[:nm])
        if not dofs:
            status = f"solver exit flag {flag}; no DOF shortfall found (numerical failure)"
        else:
            status = "infeasible: muscles cannot hold " + ", ".join(f"{n} (short by {v:+.1f})" for n, v in dofs)
        k = len(m.contacts)
        return StaticsResult(False, forces, mask.copy(), np.zeros((k, 3)), float("inf"), np.zeros(m.n_root),
                             self.ground, status, dofs, solve_ms=ms)

    # ------------------------------------------------------------------ sensitivity
    def _setup_branches(self) -> None:
        """Which leg (branch of the kinematic tree below the root) each coordinate, muscle and
        contact point belongs to. Coordinates of different legs can then be perturbed together
        in one model evaluation: no muscle, contact point or joint row depends on both, and the
        root rows (which do) are differentiated in closed form. Used with the contact ground
        model and point-mass loads only; otherwise every coordinate gets its own evaluation."""
        m = self.model
        mm = m.m
        self._branch = {}
        self._groups_ok = False
        if (not m.has_root or self.ground != "contact" or self.heel_spring > 0
                or any(np.any(t[3]) for t in m._load_terms)):
            return

        root_body = int(mm.jnt_bodyid[0])

        def branch_of(b: int) -> int:
            """The jointed body closest to the root on the path from body b up to the root."""
            top = -1
            while b != root_body and b > 0:
                if mm.body_jntnum[b] > 0:
                    top = b
                b = int(mm.body_parentid[b])
            return top

        for k, jid in enumerate(m.joint_ids):
            self._branch[m.n_root + k] = branch_of(int(mm.jnt_bodyid[jid]))
        st = m.evaluate(m.standing_posture() if m.contacts else m.posture_from_angles({}))
        mus = []
        for i in range(len(m.muscle_names)):
            brs = {self._branch[c] for c in range(m.n_root, m.n) if abs(st.B[c, i]) > 0}
            if len(brs) != 1:
                return  # a muscle spanning both legs (or none): no grouping
            mus.append(brs.pop())
        self._muscle_branch = np.array(mus)
        cb = [branch_of(c.body) for c in m.contacts]
        self._contact_branch = np.array(cb)
        self._row_branch = np.array([-1] * m.n_root + [self._branch[c] for c in range(m.n_root, m.n)])
        self._groups_ok = len(set(self._branch.values())) >= 2

    def _perturbation_groups(self, coords):
        if not getattr(self, "_groups_ok", False):
            return [(c,) for c in coords]
        by_branch: dict[int, list[int]] = {}
        singles = []
        for c in coords:
            if c in self._branch:
                by_branch.setdefault(self._branch[c], []).append(c)
            else:
                singles.append((c,))
        lists = list(by_branch.values())
        groups = [tuple(l[k] for l in lists if k < len(l)) for k in range(max(map(len, lists), default=0))]
        return singles + groups

    def _column_branches(self, mask, act, nx, nm, nrows):
        if not getattr(self, "_groups_ok", False):
            return None, None
        cols = np.empty(nx, dtype=int)
        cols[:nm] = self._muscle_branch
        pts = np.flatnonzero(mask & ~self._is_heel if self.heel_spring > 0 else mask)
        cols[nm:nm + 4 * len(pts)] = np.repeat(self._contact_branch[pts], 4)
        cols[nm + 4 * len(pts):] = -1  # root residual columns (dynamic demand): the root's
        heel_rows = [self._contact_branch[i] for i in pts if self._is_heel[i]] if self.heel_pad > 0 else []
        rows = np.concatenate([self._row_branch, np.array(heel_rows, dtype=int)[act] if len(heel_rows) else np.zeros(0, int)])
        assert len(rows) == nrows
        return cols, rows

    def _root_rotation_terms(self, st: State, mask, act, c: int, shape, nm: int):
        """∂A/∂θ_c and ∂b/∂θ_c for a root rotation θ_c (contact model), without an evaluation.

        Turning the root turns the whole body rigidly about the root origin, about the world
        axis u = R e_c. Moment arms are relative geometry and do not change; the Jacobian columns
        of every point turn with the body (J_rest ← R_u J_rest) except the root translations,
        which stay the identity. So with world-fixed pyramid edges D and gravity g:
        ∂(J_iᵀ D)/∂θ_c = [0; −J_restᵀ [u]× D], ∂b/∂θ_c = [0; M J_com,restᵀ (u × g)], and a heel
        pad's capacity k(pad − z) changes by −k ∂z/∂θ_c.
        """
        m = self.model
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, st.qpos[3:7])
        u = R.reshape(3, 3)[:, c - 3]
        n = m.n
        dA = np.zeros(shape)
        idx = np.flatnonzero(mask)
        if idx.size:
            uD = np.cross(u[:, None], self.D, axis=0)  # [u]× D, 3×4
            Jr = st.J_contact[idx][:, :, 3:]  # (k, 3, n−3)
            blocks = -(Jr.transpose(0, 2, 1) @ uD)  # (k, n−3, 4)
            dA[3:n, nm:nm + 4 * idx.size] = blocks.transpose(1, 0, 2).reshape(n - 3, 4 * idx.size)
        db = np.zeros(shape[0])
        g = np.array([0.0, 0.0, -GRAVITY])
        db[3:n] = st.total_mass * (st.J_com[:, 3:].T @ np.cross(u, g))
        if shape[0] > n:  # active heel-pad capacity rows, in the order `_ineq` makes them
            heels = [i for i in idx if self._is_heel[i]]
            for r, i in enumerate(np.asarray(heels)[act]):
                db[n + r] = -self.pad_stiffness * st.J_contact[i, 2, c]
        return dA, db

    def _root_gravity_derivative(self, st: State) -> np.ndarray:
        """(3, n): ∂/∂θ of the root-rotation rows of −τ_gravity, for the joint coordinates.

        Those rows are Rᵀ((c_com − p_root) × M g) (free-joint rotations are local): with the root
        fixed only the COM moves, so the derivative is −Rᵀ(M ∂c_com/∂θ × g).
        """
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, st.qpos[3:7])
        g = np.array([0.0, 0.0, -GRAVITY])
        return -(R.reshape(3, 3).T @ np.cross(st.total_mass * st.J_com.T, g).T)

    def problem_derivatives(self, q: np.ndarray, res: StaticsResult, st: State | None = None,
                            coords: Sequence[int] | None = None, *, step: float = 1e-6,
                            method: str = "auto") -> ProblemDerivatives:
        """∂/∂θ of the active system of `res` at posture q (see `ProblemDerivatives`).

        The active system is the equality rows followed by the active inequality rows (heel-pad
        capacity), in that order; the unknowns at an active bound are marked `fixed`. The model
        derivatives are forward differences of the model quantities with step `step` (rad or m);
        root rotations (contact model, legs independent) are in closed form. Root translations
        have zero derivative (nothing in the problem depends on them) and are skipped by
        default. The bounds' derivatives ∂f_bound/∂θ = f_bound'(L)·∂L/∂θ are analytic.

        `method`: "analytic" (closed form, one evaluation: fitted paths and the contact ground
        model), "finite_differences" (the above; works for every model and ground), or "auto"
        (analytic where it applies).
        """
        if method not in ("auto", "analytic", "finite_differences"):
            raise ValueError(f"method {method!r}: choose auto, analytic or finite_differences")
        if method == "analytic" and not self._analytic():
            raise StaticsError("analytic derivatives need geometry='fitted' and the contact ground model")
        if not res.feasible:
            raise StaticsError("no derivatives at an infeasible posture: " + res.status)
        m = self.model
        if st is None:
            st = m.evaluate(q)
        mask = res.contact_mask
        nm = len(m.muscle_names)
        own = res.kkt is not None and (res.kkt.q is st.q or np.array_equal(res.kkt.q, st.q))
        if own:
            A, b, act = res.kkt.A, res.kkt.b, res.kkt.act  # the statics' own active system
            nx = A.shape[1]
        else:
            if res.system is not None and (res.system[0] is st.q or np.array_equal(res.system[0], st.q)):
                _, A, b, C, dvec = res.system  # the problem as the solve built it at this posture
            else:
                A, b, lower, upper, rows, nm = self.problem(st, mask, res.demand, res.residual_weight)
                C, dvec = self._ineq(st, mask, A.shape[1], nm)
            nx = A.shape[1]
            act = (res.sense[nx + A.shape[0]:] & _ACTIVE).astype(bool) if len(dvec) else np.zeros(0, bool)
        if not own and act.any():
            A = np.vstack([A, C[act]])
            b = np.concatenate([b, dvec[act]])
        if own:
            # the solve keeps its factorisation only when the fixed set is the result's active set
            fixed = res.kkt.fixed.copy()
        else:
            fixed = np.zeros(nx, bool)
            fixed[: nm] = res.active_lower | res.active_upper
            if self.ground == "contact":
                fixed[nm:] = (res.sense[nm:nx] & _ACTIVE).astype(bool)
        at_lower = np.zeros(nx, bool)
        at_lower[:nm] = res.active_lower
        if self.ground == "contact":
            at_lower[nm:] = fixed[nm:]
        if coords is None:
            first = 3 if m.has_root else 0
            coords, cols = list(range(first, m.n)), slice(first, m.n)
        else:
            coords = [int(c) for c in coords]
            cols = None
        factor = res.kkt if own else None
        if method != "finite_differences" and self._analytic():
            return self._analytic_derivatives(q, res, st, coords, mask, A, b, act, fixed, at_lower, nm, factor, cols)
        col = {c: j for j, c in enumerate(coords)}
        nc, nr = len(coords), A.shape[0]
        dA_out = np.zeros((nc, nr, nx))
        db_out = np.zeros((nc, nr))
        dbound_out = np.zeros((nc, nx))
        branch_cols, branch_rows = self._column_branches(mask, act, nx, nm, nr)
        root_grav = self._root_gravity_derivative(st) if branch_cols is not None else None
        groups = self._perturbation_groups(coords)
        if branch_cols is not None:
            # Root rotations in closed form (same conditions as the leg grouping): no evaluation.
            # Their bounds do not move: muscle lengths are unchanged by a rigid turn.
            for c in (3, 4, 5):
                if c not in col:
                    continue
                dA_out[col[c]], db_out[col[c]] = self._root_rotation_terms(st, mask, act, c, A.shape, nm)
            groups = [g for g in groups if not (len(g) == 1 and g[0] in (3, 4, 5))]
        for group in groups:
            e = np.zeros(m.n)
            e[list(group)] = step
            stp = m.evaluate(m.integrate(q, e), bounds=False)
            # the demand is held constant over a step (it comes from the clip's timing)
            A2, b2, _, _, _, _ = self.problem(stp, mask, res.demand, res.residual_weight)
            C2, d2 = self._ineq(stp, mask, nx, nm)
            A2 = np.vstack([A2, C2[act]])
            b2 = np.concatenate([b2, d2[act]])
            dA_all = (A2 - A) / step
            db_all = (b2 - b) / step
            # Bounds move with the muscle lengths: ∂f_bound/∂θ = f_bound'(L)·∂L/∂θ = −f_bound'(L)·Bᵀ
            # (analytic; the contact weights' bounds 0 and ∞ do not move).
            e_dir = e / step
            dL = -(st.B.T @ e_dir)
            dbound_all = np.zeros(nx)
            dbound_all[:nm] = np.where(at_lower[:nm], st.df_min_dL, st.df_max_dL) * dL
            for c in group:
                j = col[c]
                if len(group) == 1:
                    dA_out[j], db_out[j], dbound_out[j] = dA_all, db_all, dbound_all
                else:
                    # Each coordinate of the group owns the columns/rows of its own leg.
                    br = self._branch[c]
                    cm = branch_cols == br
                    dA_out[j] = np.where(cm[None, :], dA_all, 0.0)
                    dbound_out[j] = np.where(cm, dbound_all, 0.0)
                    db = np.where(branch_rows == br, db_all, 0.0)
                    db[3:6] = root_grav[:, c]
                    db_out[j] = db
        return ProblemDerivatives(coords=coords, A=A, b=b, x=res.x.copy(), fixed=fixed, at_lower=at_lower,
                                  n_muscles=nm, hessian=self._hessian(nx, nm, res.residual_weight), db=db_out,
                                  dbound=dbound_out, dA_dense=dA_out, factor=factor)

    def _analytic(self) -> bool:
        """Closed-form model derivatives apply: fitted paths and the contact ground model (the
        prescribed ground force is a clipped lever rule, differentiated by finite differences)."""
        return self.model.geometry == "fitted" and self.ground == "contact"

    def _analytic_derivatives(self, q, res, st, coords, mask, A, b, act, fixed, at_lower, nm, factor=None,
                              cs=None) -> ProblemDerivatives:
        """`problem_derivatives` in closed form from one evaluation (see the class docstring of
        ProblemDerivatives): ∂B/∂θ = −∂²L/∂θ² from the path fit, ∂J_c/∂θ and ∂τ_g/∂θ from the
        chain formulas of muscleik.kinematics, bounds through f_bound'(L)·∂L/∂θ."""
        m = self.model
        n, nx, nr = m.n, A.shape[1], A.shape[0]
        if cs is None:
            cs = _columns(coords)
        nc = len(coords)
        H = m.length_hessians(st.q, st)
        kin = st.kinematic_terms
        last = self._pyramid_points
        if last is not None and last[0] is mask and last[1] is not None:
            pts = last[1]  # the solve's, for the result's own (unchanged) mask
        else:
            pts = np.flatnonzero(mask & ~self._is_heel if self.heel_spring > 0 else mask)  # pyramid columns J_iᵀ D
        db = np.zeros((nc, nr))
        dbound = np.zeros((nc, nx))
        if kin.compiled and numba is not None:
            pairs, mutual = _ancestor_pairs(kin.anc)
            _gravity_and_bound_terms(kin.cdof, kin.com_offset, kin.dof_mass, kin.gravity, kin.J_points, kin.n_contacts,
                                     kin.load_wrench, pairs, mutual, kin.dof_coord, kin.G, kin.curvature,
                                     np.asarray(coords, np.int64), res.active_lower, st.df_min_dL, st.df_max_dL, st.B,
                                     db, dbound)
        else:
            db[:, :n] = -kin.gravity_stiffness()[:, cs].T
            dbound[:, :nm] = np.where(at_lower[:nm], st.df_min_dL, st.df_max_dL) * -st.B[cs]
        Jc = st.J_contact
        if self.heel_spring > 0:
            # b −= Σ_heels J_kᵀ F_k with F_k,z = k_s·max(0, pad − z_k)
            F = self.heel_spring_forces(st)
            on = self._is_heel & (st.contact_pos[:, 2] < self.heel_pad)
            db[:, :n] -= kin.force_stiffness(F, np.arange(len(F)))[:, cs].T
            dF = -self.heel_spring * np.where(on[:, None], Jc[:, 2, cs], 0.0)  # (k, nc)
            db[:, :n] -= (Jc[:, 2, :].T @ dF).T
        if nr > n:  # active heel-pad capacity rows k·(pad − z), in the order `_ineq` makes them
            heels = np.array([i for i in np.flatnonzero(mask) if self._is_heel[i]], int)[act]
            db[:, n:] = -self.pad_stiffness * Jc[heels, 2][:, cs].T
        return ProblemDerivatives(coords=coords, A=A, b=b, x=res.x.copy(), fixed=fixed, at_lower=at_lower,
                                  n_muscles=nm, hessian=self._cost_weights(nx, nm, res.residual_weight), db=db, dbound=dbound,
                                  muscle_hessians=H, kinematics=kin, points=pts, friction_basis=self.D,
                                  factor=factor, _cols=(coords, cs))

    def effort_gradient(self, q: np.ndarray, res: StaticsResult, st: State | None = None,
                        derivs: ProblemDerivatives | None = None) -> np.ndarray:
        """∂E/∂θ (n,) of the static-optimisation cost E(θ) = res.cost = ½ Σ h_i x_i² at posture q,
        contact set and active set fixed (per rad or m).

        Envelope theorem: with the Lagrangian L = E + νᵀ(A x − b) + μᵀ(x_F − bound_F(θ)) of the
        active system, dE/dθ_c = ∂L/∂θ_c = νᵀ(∂A/∂θ_c x − ∂b/∂θ_c) − μᵀ ∂bound_F/∂θ_c, and
        stationarity on the unknowns at a bound gives μ = −(H x + Aᵀν)_F. No second solve: the
        multipliers and `problem_derivatives` (pass `derivs` to reuse the ones the IK step
        computed for ∂f/∂θ) are all it needs.
        """
        if not res.feasible:
            raise StaticsError("no effort gradient at an infeasible posture: " + res.status)
        if derivs is None:
            derivs = self.problem_derivatives(q, res, st)
        nu = derivs.multipliers()
        g = (derivs.dA_x() - derivs.db) @ nu
        fixed = derivs.fixed
        if fixed.any():
            mu = -(derivs.hessian * derivs.x + derivs.A.T @ nu)[fixed]
            g -= derivs.dbound[:, fixed] @ mu
        out = np.zeros(self.model.n)
        out[derivs.coords] = g
        return out

    def sensitivity(self, q: np.ndarray, res: StaticsResult, st: State | None = None, *,
                    step: float = 1e-6, coords: np.ndarray | None = None, full: bool = False,
                    derivs: ProblemDerivatives | None = None):
        """∂f/∂θ (m × n) at posture q for the solution `res`, active set and contact set fixed.

        Implicit differentiation of the KKT conditions of the QP with the model derivatives of
        `problem_derivatives` (pass `derivs` to reuse ones already computed; `step` and `coords`
        are then ignored). Columns of coordinates not differentiated are zero. `full=True` also
        returns ∂x/∂θ of all unknowns (muscles, then contact β).
        """
        if not res.feasible:
            raise StaticsError("no sensitivity at an infeasible posture: " + res.status)
        m = self.model
        if derivs is None:
            derivs = self.problem_derivatives(q, res, st, coords, step=step)
        out = derivs._solve_kkt_compiled(n=m.n)
        if out is None:
            dx = derivs.solve_kkt_numpy()
            out = np.zeros((dx.shape[0], m.n))
            out[:, derivs.coords] = dx
        nm = derivs.n_muscles
        if full:
            # Also ∂x/∂θ for every QP unknown (the contact pyramid weights β after the muscles).
            return out[:nm], out
        return out[:nm]
