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
