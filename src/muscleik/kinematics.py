"""Second-order kinematics from one forward-kinematics pass: ∂J/∂θ of points, ∂τ_gravity/∂θ.

MuJoCo gives Jacobians (first order) but no derivatives of them; the statics sensitivity needs
∂(J_contactᵀ)/∂θ and the gravity stiffness ∂τ_g/∂θ. On a kinematic tree both follow from the
joint axes ω_j and point Jacobian columns J_j of the same pass (the cross-product formulas of a
chain): for a point fixed on a body,

    ∂J_j/∂q_i = ω_i × J_j   if dof i is dof j or one of its ancestors (i moves j's axis rigidly),
              = ω_j × J_i   if dof j is a strict ancestor of i (only the point moves, by J_i),
              = 0           otherwise,

with ω = 0 for slides and translations. The free joint's rotations are local (θ ⊕ Δθ turns the
body about R e_c), which makes each of the three act like an ancestor of the others. Gravity:
τ_j = g·V_j with V_j = M_j J_j(C_j) (mass and COM of the subtree the dof moves), so ∂τ_j/∂q_i
is g·(ω_i × V_j) or g·(ω_j × V_i) by the same rule. Independent coordinates enter through the
coupling G = ∂q_full/∂θ and its derivative ∂G/∂θ (the knee's polynomials):

    ∂(J G)/∂θ_c = Gᵀ-contracted H + J ∂G/∂θ_c.

Nothing here calls MuJoCo: the inputs are arrays the model evaluation already read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def dof_ancestry(parent: np.ndarray, local_rotations: tuple[int, ...] = ()) -> np.ndarray:
    """(nv, nv) bool: anc[i, j] = dof i is dof j or one of its ancestors in the dof tree.

    `local_rotations`: dofs that all act as ancestors of one another (the free joint's
    rotations, integrated in the local frame).
    """
    nv = len(parent)
    anc = np.zeros((nv, nv), bool)
    for j in range(nv):
        i = j
        while i >= 0:
            anc[i, j] = True
            i = int(parent[i])
    if local_rotations:
        r = np.asarray(local_rotations)
        anc[np.ix_(r, r)] = True
    return anc


def point_dofs(bodies: np.ndarray, parent_body: np.ndarray, body_dofadr: np.ndarray,
               body_dofnum: np.ndarray, nv: int) -> np.ndarray:
    """(P, nd) the dofs that can move each point's body, padded with `nv` (a dummy dof).

    A point on a foot is moved by the root and one leg only: its Hessian is (nd × nd), not
    (nv × nv).
    """
    def chain(b: int) -> list[int]:
        dofs: list[int] = []
        while b > 0:
            dofs += range(int(body_dofadr[b]), int(body_dofadr[b] + body_dofnum[b]))
            b = int(parent_body[b])
        return sorted(dofs)

    chains = [chain(int(b)) for b in bodies]
    nd = max((len(c) for c in chains), default=0)
    out = np.full((len(chains), nd), nv, int)
    for p, c in enumerate(chains):
        out[p, : len(c)] = c
    return out


def point_hessian(J: np.ndarray, w: np.ndarray, anc: np.ndarray) -> np.ndarray:
    """H[p, x, j, i] = ∂J[p, x, j]/∂q_i for points p fixed on bodies.

    J: (P, 3, nd) point Jacobians; w: (P, 3, nd) angular Jacobians of the points' bodies
    (columns zero for dofs that do not move the body); anc (P or 1, nd, nd) from `dof_ancestry`.
    """
    # X[p, :, i, j] = ω_i × J_j, written out (np.cross is slow on arrays this small).
    w0, w1, w2 = w[:, 0, :, None], w[:, 1, :, None], w[:, 2, :, None]
    J0, J1, J2 = J[:, 0, None, :], J[:, 1, None, :], J[:, 2, None, :]
    X = np.empty(J.shape[:2] + (J.shape[2], J.shape[2]))
    X[:, 0] = w1 * J2 - w2 * J1
    X[:, 1] = w2 * J0 - w0 * J2
    X[:, 2] = w0 * J1 - w1 * J0
    # ∂J_j/∂q_i = X[i, j] where i is an ancestor-or-self of j, else X[j, i]
    return np.where(anc.transpose(0, 2, 1)[:, None], X.transpose(0, 1, 3, 2), X)


@dataclass(frozen=True)
class KinematicTerms:
    """What one evaluation read from MuJoCo that the second derivatives need (world frame, SI).

    nv = full dofs, n = independent coordinates, P = points (contacts, then load points).
    """

    G: np.ndarray  # (nv, n)
    # ∂G/∂θ: MuJoCo's joint equalities tie each dependent dof to one master coordinate, so
    # ∂G[j, a]/∂θ_c is curvature[j, a] for c = a and 0 otherwise.
    curvature: np.ndarray  # (nv, n)
    cdof: np.ndarray  # (nv, 6) MuJoCo's dof motion [angular; linear] at each dof's subtree COM frame
    com_offset: np.ndarray  # (nv, 3) COM of the subtree dof j moves − COM of its tree's root subtree
    dof_mass: np.ndarray  # (nv,) mass of the subtree dof j moves
    anc: np.ndarray  # (nv, nv) dof ancestry
    J_points: np.ndarray  # (P, 3, nv) Jacobians of the contact points then the load points
    w_points: np.ndarray  # (P, 3, nv) angular Jacobians of their bodies
    n_contacts: int
    load_wrench: np.ndarray  # (P − n_contacts, 3) force on each load point (N, world): m g + F
    gravity: np.ndarray  # (3,)
    point_dofs: np.ndarray  # (P, nd) from `point_dofs` (padded with nv)
    point_anc: np.ndarray  # (P, nd, nd) ancestry among each point's dofs

    @property
    def axes(self) -> np.ndarray:
        """(3, nv) world axis of every dof (0 for slides)."""
        return self.cdof[:, :3].T

    @property
    def V(self) -> np.ndarray:
        """(3, nv) Σ_b m_b J_j(c_b) over the bodies dof j moves (kg·m or kg·m/rad): the subtree's
        mass times the velocity of its COM under dof j."""
        w, r = self.cdof[:, :3], self.com_offset
        lin = self.cdof[:, 3:].T + np.stack([w[:, 1] * r[:, 2] - w[:, 2] * r[:, 1], w[:, 2] * r[:, 0] - w[:, 0] * r[:, 2],
                                             w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]])
        return self.dof_mass * lin

    def point_jacobian_derivatives(self) -> np.ndarray:
        """(P, 3, n, n): dJ[p, :, a, c] = ∂J_θ[p, :, a]/∂θ_c of J_θ = J G."""
        P = len(self.J_points)
        n = self.G.shape[1]
        if P == 0:
            return np.zeros((0, 3, n, n))
        idx = self.point_dofs
        pad = np.zeros((P, 3, 1))
        J = np.take_along_axis(np.concatenate([self.J_points, pad], axis=2), idx[:, None, :], axis=2)
        w = np.take_along_axis(np.concatenate([self.w_points, pad], axis=2), idx[:, None, :], axis=2)
        H = point_hessian(J, w, self.point_anc)  # (P, 3, nd, nd)
        Gp = np.concatenate([self.G, np.zeros((1, n))])[idx]  # (P, nd, n)
        out = Gp.transpose(0, 2, 1)[:, None] @ H @ Gp[:, None]
        diag = self.J_points @ self.curvature  # (P, 3, n)
        i = np.arange(n)
        out[:, :, i, i] += diag
        return out

    def _stiffness(self, Y: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(n, n) S[a, c] = ∂τ[a]/∂θ_c of a generalised force τ_j = Σ F·J_j(point) of world-fixed
        forces, from Y (3, nv) = Σ J_j(point) × F and τ (nv,) in full dofs.

        F·∂J_j/∂q_i is F·(ω_i × J_j) = ω_i·(J_j × F) = T[i, j] when i is an ancestor-or-self of j,
        T[j, i] when j is a strict ancestor of i, 0 for dofs on different branches; the coupling
        adds τ·∂G/∂θ on the diagonal."""
        T = self.axes.T @ Y
        anc = self.anc
        W = np.where(anc, T, np.where(anc.T, T.T, 0.0))  # W[i, j] = ∂τ_j/∂q_i
        G = self.G
        S = G.T @ W.T @ G
        S.flat[:: S.shape[0] + 1] += tau @ self.curvature  # the diagonal
        return S

    def gravity_stiffness(self) -> np.ndarray:
        """(n, n): S[a, c] = ∂τ_g[a]/∂θ_c, gravity on the model's bodies plus the loads."""
        g = self.gravity
        V = self.V
        Y = np.stack([V[1] * g[2] - V[2] * g[1], V[2] * g[0] - V[0] * g[2], V[0] * g[1] - V[1] * g[0]])  # V_j × g
        tau = g @ V
        if len(self.load_wrench):
            Yl, taul = _moments(self.J_points[self.n_contacts:], self.load_wrench)
            Y, tau = Y + Yl, tau + taul
        return self._stiffness(Y, tau)

    def force_stiffness(self, F: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """(n, n): K[a, c] = Σ_p F_p·∂J_θ[p, :, a]/∂θ_c, for world-fixed forces F (P', 3) on the
        points `points` (indices; default all): the contraction of `point_jacobian_derivatives`
        with forces, without building it."""
        J = self.J_points if points is None else self.J_points[points]
        return self._stiffness(*_moments(J, F))

    def contracted_point_derivatives(self, nu: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """(P', 3, n): Z[p, :, c] = Σ_a ν_a ∂J_θ[p, :, a]/∂θ_c, for weights ν (n,) over the
        coordinates: the contraction of `point_jacobian_derivatives` with ν over its column
        index, without building it. With u = G ν, Σ_j u_j ∂J_j/∂q_i = ω_i × Σ_{j: i anc j} u_j J_j
        + (Σ_{j strict anc i} u_j ω_j) × J_i."""
        J = self.J_points if points is None else self.J_points[points]
        P, _, nv = J.shape
        u = self.G @ nu
        anc_t, strict = _ancestry_weights(self.anc)
        a = self.axes
        # The (P', 3) leading axes flattened: one matrix product each, not P'·3 small ones.
        S1 = ((J * u).reshape(3 * P, nv) @ anc_t).reshape(P, 3, nv)  # Σ_j anc[i, j] u_j J_j
        S2 = (a * u) @ strict  # (3, nv): Σ_j strict anc[j, i] u_j ω_j
        Z = np.empty_like(S1)
        Z[:, 0] = a[1] * S1[:, 2] - a[2] * S1[:, 1] + S2[1] * J[:, 2] - S2[2] * J[:, 1]
        Z[:, 1] = a[2] * S1[:, 0] - a[0] * S1[:, 2] + S2[2] * J[:, 0] - S2[0] * J[:, 2]
        Z[:, 2] = a[0] * S1[:, 1] - a[1] * S1[:, 0] + S2[0] * J[:, 1] - S2[1] * J[:, 0]
        n = self.G.shape[1]
        Jf = J.reshape(3 * P, nv)
        return ((Z.reshape(3 * P, nv) @ self.G) + (Jf @ self.curvature) * nu).reshape(P, 3, n)


_ANCESTRY_WEIGHTS: dict[int, tuple] = {}


def _ancestry_weights(anc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ancᵀ, strict ancestry anc ∧ ¬ancᵀ) as float matrices, made once per model's ancestry
    array (the dict keeps the array itself, so its id cannot be reused while cached)."""
    hit = _ANCESTRY_WEIGHTS.get(id(anc))
    if hit is None or hit[0] is not anc:
        hit = (anc, np.ascontiguousarray(anc.T, dtype=float), (anc & ~anc.T).astype(float))
        _ANCESTRY_WEIGHTS[id(anc)] = hit
    return hit[1], hit[2]


def _moments(J: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Y (3, nv) = Σ_p J_p[:, j] × F_p and τ (nv,) = Σ_p F_p·J_p[:, j] for point Jacobians J
    (P, 3, nv) and forces F (P, 3)."""
    P, _, nv = J.shape
    Wt = (F.T @ J.reshape(P, 3 * nv)).reshape(3, 3, nv)  # Wt[c, b, j] = Σ_p F_pc J_pbj
    Y = np.stack([Wt[2, 1] - Wt[1, 2], Wt[0, 2] - Wt[2, 0], Wt[1, 0] - Wt[0, 1]])
    return Y, Wt[0, 0] + Wt[1, 1] + Wt[2, 2]


@dataclass(frozen=True)
class KinematicDerivatives:
    """∂/∂θ of the contact Jacobians and of the gravity torque at one posture."""

    dJ_contact: np.ndarray  # (k, 3, n, n): [k, :, a, c] = ∂J_contact[k, :, a]/∂θ_c
    dtau_gravity: np.ndarray  # (n, n): [a, c] = ∂τ_gravity[a]/∂θ_c (N·m per rad, N per m)

    @classmethod
    def from_terms(cls, t: KinematicTerms) -> "KinematicDerivatives":
        dJ = t.point_jacobian_derivatives()
        return cls(dJ[: t.n_contacts], t.gravity_stiffness())
