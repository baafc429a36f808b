"""Inverse dynamics of posture sequences.

Oracle: a motion made by MuJoCo's forward dynamics (RK4) of the model in free flight, driven by
known joint torques: the inverse dynamics of its sampled postures must give back those torques
on the joints and nothing on the root besides gravity (nothing touches the body: a flight
phase). The filter is checked against closed-form signals.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from muscleik import dynamics as dyn
from muscleik.model import Model

RATE = 500.0


@pytest.fixture(scope="module")
def model():
    return Model()


@pytest.fixture(scope="module")
def flight(model):
    """(postures (T, nq), applied joint torques (T, joints)) of 0.4 s of free flight."""
    m = copy.deepcopy(model.m)
    off = mujoco.mjtDisableBit
    m.opt.disableflags |= (int(off.mjDSBL_CONTACT) | int(off.mjDSBL_LIMIT) | int(off.mjDSBL_ACTUATION)
                           | int(off.mjDSBL_SPRING) | int(off.mjDSBL_DAMPER))
    m.dof_armature[:] = 0.0  # the inverse dynamics models a body without rotor inertia
    m.opt.timestep = 2.5e-4
    m.opt.integrator = int(mujoco.mjtIntegrator.mjINT_RK4)
    m.eq_solref[:, 0] = 0.002  # stiff couplings: the dependent joints follow their polynomials
    d = mujoco.MjData(m)
    d.qpos[:] = model.full_qpos(model.standing_posture())
    d.qvel[:3] = [1.2, 0.0, 1.0]  # thrown forward and up
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    jd = model._jdof
    rng = np.random.default_rng(0)
    amp = rng.uniform(-1, 1, len(jd)) * 5.0 * np.diag(M)[jd]  # about 5 rad/s² on every joint
    freq, phase = rng.uniform(1, 3, len(jd)), rng.uniform(0, 2 * np.pi, len(jd))
    sub = int(round(1.0 / (RATE * m.opt.timestep)))
    qs, taus = [], []
    for _ in range(int(0.4 * RATE)):
        qs.append(np.concatenate([d.qpos[:7], d.qpos[model._jqpos]]))
        taus.append(amp * np.sin(2 * np.pi * freq * d.time + phase))
        for _ in range(sub):
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[jd] = amp * np.sin(2 * np.pi * freq * d.time + phase)
            mujoco.mj_step(m, d)
    return np.array(qs), np.array(taus)


def test_inverse_dynamics_recovers_forward_dynamics(model, flight):
    qs, taus = flight
    mo, D = dyn.demand(model, qs, RATE, cutoff_hz=None)
    g = np.array([model.evaluate(q, bounds=False).tau_gravity for q in mo.q])
    inner = slice(2, -2)  # one-sided differences at the two ends
    joint = (D - g)[inner, model.n_root:]
    assert np.abs(joint - taus[inner]).max() < 0.02  # N·m, against torques up to ~60 N·m
    assert np.abs(taus).max() > 5.0
    # flight: the root needs nothing but gravity (weight 735 N)
    res = dyn.root_residual(model, mo, D)[inner]
    assert np.abs(res).max() < 0.05
    # and the demand is not trivially gravity: the body accelerates relative to free fall
    assert np.abs(D[inner, model.n_root:]).max() > 5.0


def test_filtered_flight_keeps_the_root_residual_small(model, flight):
    """With the lab's 6 Hz filter the residual is no longer exact, but stays about 1 % of body
    weight even over a clip this short (the end padding keeps the accelerations at the ends)."""
    qs, _ = flight
    mo, D = dyn.demand(model, qs, RATE, cutoff_hz=6.0)
    res = dyn.root_residual(model, mo, D)
    weight = model.body_mass * 9.81
    assert np.abs(res[:, :3]).max() < 0.02 * weight


def test_lowpass_keeps_a_parabola_and_removes_noise():
    rate = 100.0
    t = np.arange(200) / rate
    clean = 0.3 + 1.5 * t - 4.9 * t**2
    noisy = clean + 0.01 * np.sin(2 * np.pi * 30.0 * t)
    y = dyn.lowpass(noisy, rate, 6.0)
    assert np.abs(y - clean)[10:-10].max() < 1e-3
    assert np.abs(y - clean).max() < 5e-3  # the end padding is fitted on the noisy samples
    acc = np.gradient(np.gradient(y, 1 / rate, edge_order=2), 1 / rate, edge_order=2)
    assert np.abs(acc[10:-10] + 9.8).max() < 0.3  # the second derivative survives,
    assert np.abs(acc + 9.8).max() < 2.0  # ends included (filtfilt with its own padding: 39 m/s² off)
    # a 2 Hz sine passes, a 20 Hz one is removed (4th-order response at 6 Hz: |H|² = 1/(1+(f/fc)^4))
    s2, s20 = np.sin(2 * np.pi * 2 * t), np.sin(2 * np.pi * 20 * t)
    assert np.abs(dyn.lowpass(s2, rate, 6.0) - s2)[20:-20].max() < 0.03
    assert np.abs(dyn.lowpass(s20, rate, 6.0))[20:-20].max() < 0.01


def test_bad_motion_input(model):
    q = model.standing_posture()
    with pytest.raises(dyn.DynamicsError, match="at least 3 postures"):
        dyn.motion(model, np.array([q, q]), 100.0)
    qs = np.array([q] * 5)
    qs[2, 9] = np.nan
    with pytest.raises(dyn.DynamicsError, match="NaN"):
        dyn.motion(model, qs, 100.0)
    with pytest.raises(dyn.DynamicsError, match="rate"):
        dyn.motion(model, np.array([q] * 5), 0.0)
    with pytest.raises(dyn.DynamicsError, match="cut-off"):
        dyn.lowpass(np.zeros((10, 2)), 100.0, -1.0)


# ============================================================================ statics with demand
from muscleik.statics import Statics  # noqa: E402


def _generalised(model, st, res) -> np.ndarray:
    """B f + Σ J_iᵀ F_i + residual, recomputed from the reported forces (not the QP's own rows)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, st.qpos[3:7])
    r = np.concatenate([res.residual_force, R.reshape(3, 3).T @ res.residual_moment])
    tau = st.B @ res.forces + np.einsum("kin,ki->n", st.J_contact, res.contact_forces)
    tau[: model.n_root] += r
    return tau


def test_default_demand_keeps_the_static_problem(model):
    st = model.evaluate(model.standing_posture())
    a = Statics(model).solve(st)
    b = Statics(model).solve(st, demand=np.zeros(model.n))
    assert a.feasible and b.feasible
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    assert np.all(a.residual_force == 0) and np.all(a.residual_moment == 0)


def test_demand_enters_the_equilibrium(model, flight):
    """Standing posture, feet on the floor, a demand as a real motion has (here: the free-flight
    clip's own demand at one frame): the reported forces satisfy B f + J_cᵀλ + r = demand − τ_g."""
    qs, _ = flight
    mo, D = dyn.demand(model, qs, RATE, cutoff_hz=None)
    st = model.evaluate(model.standing_posture())
    d = 0.2 * D[50]  # a fraction: the feet must be able to push it
    d[: model.n_root] = 0.0
    d[2] = 150.0  # and the body accelerating upward: the ground pushes 150 N more
    # residuals priced like OpenSim's 1 N actuators against muscle activations (cost (f/A)², A ≤ 1)
    w = 1.0 / model.muscle.f0.max()
    res = Statics(model).solve(st, demand=d, residual_weight=(w, w))
    assert res.feasible
    np.testing.assert_allclose(_generalised(model, st, res), d - st.tau_gravity, atol=1e-5 * 735)
    assert sum(res.grf_vertical(model).values()) > model.body_mass * 9.81 + 100.0


def test_flight_needs_no_residual_with_its_demand(model, flight):
    """In flight (no contact) the static rule has no solution; with the demand of the motion
    the root needs nothing, and without it the residual takes the whole weight."""
    qs, _ = flight
    mo, D = dyn.demand(model, qs, RATE, cutoff_hz=None)
    s = Statics(model)
    k = 100
    st = model.evaluate(mo.q[k])
    none = np.zeros(len(model.contacts), bool)
    assert not s.solve(st, none).feasible  # static rule: nothing holds the body up
    res = s.solve(st, none, demand=D[k], residual_weight=(1.0, 1.0))
    assert res.feasible
    assert np.abs(res.residual_force).max() < 0.05 and np.abs(res.residual_moment).max() < 0.05
    res0 = s.solve(st, none, residual_weight=(1.0, 1.0))
    assert res0.residual_force[2] == pytest.approx(model.body_mass * 9.81, rel=1e-4)


def test_residual_qp_agrees_with_a_second_solver(model, flight):
    import quadprog

    qs, _ = flight
    _, D = dyn.demand(model, qs, RATE, cutoff_hz=None)
    s = Statics(model)
    st = model.evaluate(model.standing_posture())
    mask = s.contact_mask(st)
    d = 0.1 * D[60]
    res = s.solve(st, mask, demand=d, residual_weight=(5.0, 2.0))
    rw = (5.0, 2.0)
    A, b, lo, up, _, nm = s.problem(st, mask, d, rw)
    h = s._hessian(A.shape[1], nm, rw)
    n = A.shape[1]
    flo, fup = np.isfinite(lo), np.isfinite(up)
    C = np.hstack([A.T, np.eye(n)[:, flo], -np.eye(n)[:, fup]])
    bb = np.concatenate([b, lo[flo], -up[fup]])
    x = quadprog.solve_qp(np.diag(h), np.zeros(n), C, bb, meq=A.shape[0])[0]
    np.testing.assert_allclose(res.x, x, atol=1e-5 * max(1, np.abs(x).max()))
    np.testing.assert_allclose(res.residual_force, x[n - 6: n - 3], atol=1e-5 * max(1, np.abs(x).max()))
    # a tighter residual weight moves load from the residual to muscles and ground
    tight = s.solve(st, mask, demand=d, residual_weight=(0.05, 0.02))
    assert np.linalg.norm(tight.residual_force) < np.linalg.norm(res.residual_force) or np.linalg.norm(res.residual_force) < 1e-6


def test_bad_demand_and_weight(model):
    st = model.evaluate(model.standing_posture())
    s = Statics(model)
    with pytest.raises(ValueError, match="demand must be"):
        s.solve(st, demand=np.zeros(3))
    with pytest.raises(ValueError, match="demand must be"):
        s.solve(st, demand=np.full(model.n, np.nan))
    with pytest.raises(ValueError, match="residual_weight"):
        s.solve(st, residual_weight=(0.0, 1.0))
