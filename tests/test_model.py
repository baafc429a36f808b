"""Model quantities against independent oracles: finite differences and MuJoCo's own functions."""

import mujoco
import numpy as np
import pytest

from muscleik.model import Load, Model, ModelError


def _fd(model, q, fn, h=1e-6):
    """Central differences of fn(state) along every independent coordinate."""
    cols = []
    for k in range(model.n):
        e = np.zeros(model.n)
        e[k] = h
        a = fn(model.evaluate(model.integrate(q, e), bodies=("pelvis", "toes_r")))
        b = fn(model.evaluate(model.integrate(q, -e), bodies=("pelvis", "toes_r")))
        cols.append((a - b) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.fixture(scope="module")
def bent(model, stand):
    rng = np.random.default_rng(3)
    dq = rng.normal(0, 0.15, model.n)
    dq[:3] = 0
    return model.integrate(stand, dq)


def test_com_and_point_jacobians_match_finite_differences(model, bent):
    st = model.evaluate(bent, bodies=("pelvis", "toes_r"))
    np.testing.assert_allclose(st.J_com, _fd(model, bent, lambda s: s.com), atol=2e-7)
    np.testing.assert_allclose(st.J_contact, _fd(model, bent, lambda s: s.contact_pos), atol=2e-7)
    np.testing.assert_allclose(st.J_body["toes_r"][:3], _fd(model, bent, lambda s: s.body_pos["toes_r"]), atol=2e-7)


def test_moment_arms_are_minus_length_gradient_along_the_coupling(model, bent):
    st = model.evaluate(bent)
    dL = _fd(model, bent, lambda s: s.length)
    np.testing.assert_allclose(st.B, -dL.T, atol=1e-7)


def test_knee_coupling_changes_vaslat_moment_arm(model):
    q = model.posture_from_angles({})
    st = model.evaluate(q)
    i = model.muscle_names.index("vaslat_r")
    k = model.index["knee_angle_r"]
    assert st.B[k, i] == pytest.approx(-0.0387, abs=0.0005)
    # Without the chain rule only the knee_angle dof's own column counts: the published wrong value.
    naive = -(model._moment[model.muscle_ids][i] @ model.G0)[k]
    assert naive == pytest.approx(-0.0495, abs=0.001)


def test_dependent_joints_satisfy_the_model_equality_constraints(model, bent):
    st = model.evaluate(bent)
    d = mujoco.MjData(model.m)
    d.qpos[:] = st.qpos
    mujoco.mj_forward(model.m, d)
    assert d.ne == 14
    assert np.abs(d.efc_pos[: d.ne]).max() < 1e-12


def test_hill_bounds_match_mujoco_actuator_force(model, bent):
    st = model.evaluate(bent)
    d = mujoco.MjData(model.m)
    d.qpos[:] = st.qpos
    for act, expected in ((0.0, st.f_min), (1.0, st.f_max)):
        d.act[:] = act
        mujoco.mj_forward(model.m, d)
        np.testing.assert_allclose(-d.actuator_force[model.muscle_ids], expected, rtol=1e-10, atol=1e-9)


def test_hill_bound_derivatives_match_finite_differences(model, bent):
    st = model.evaluate(bent)
    from muscleik.muscles import force_bounds

    h = 1e-7
    lo_p, hi_p, _, _ = force_bounds(model.muscle, st.length + h)
    lo_m, hi_m, _, _ = force_bounds(model.muscle, st.length - h)
    np.testing.assert_allclose(st.df_min_dL, (lo_p - lo_m) / (2 * h), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(st.df_max_dL, (hi_p - hi_m) / (2 * h), rtol=1e-5, atol=1e-3)


def test_gravity_generalised_force_matches_mujoco_rne(model, bent):
    st = model.evaluate(bent)
    d = mujoco.MjData(model.m)
    d.qpos[:] = st.qpos
    mujoco.mj_forward(model.m, d)  # qvel = 0: qfrc_bias is the gravity term
    np.testing.assert_allclose(st.tau_gravity, -(st.G.T @ d.qfrc_bias), atol=1e-9)


def test_point_mass_load_adds_weight_and_moves_com(stand):
    m0 = Model()
    m1 = Model(loads=[Load("chest", 40.0)])
    s0, s1 = m0.evaluate(stand), m1.evaluate(stand)
    assert s1.total_mass == pytest.approx(s0.total_mass + 40.0)
    assert s1.tau_gravity[2] == pytest.approx(s0.tau_gravity[2] - 40.0 * 9.81)
    assert s1.com[2] > s0.com[2]


def test_standing_posture_has_feet_flat_on_floor(model, stand):
    st = model.evaluate(stand)
    assert np.abs(st.contact_pos[:, 2]).max() < 1e-6
    toes = st.contact_pos[:, 0]
    assert toes.min() < st.com[0] < toes.max()


def test_joint_limits_can_be_switched_off():
    m = Model(joint_limits=False)
    assert np.isinf(m.lower[m.index["ankle_angle_r"]])
    m.set_joint_limits(True)
    assert m.upper[m.index["ankle_angle_r"]] == pytest.approx(0.5236, abs=1e-3)


def test_bad_input_gives_clear_errors(model, stand):
    q = stand.copy()
    q[8] = np.nan
    with pytest.raises(ModelError, match="non-finite.*hip_adduction_r"):
        model.evaluate(q)
    with pytest.raises(ModelError, match="unknown segment 'shoulder'"):
        Model(loads=[Load("shoulder", 10)])
    with pytest.raises(ModelError, match="mass must be"):
        Model(loads=[Load("chest", -5)])
    with pytest.raises(ModelError, match="expected SEGMENT=KG"):
        Load.parse("chest40")
    with pytest.raises(ModelError, match="does not exist"):
        Model("no/such/model.xml")


def test_trunk_variant_adds_a_lumbar_joint_held_by_two_muscles():
    from muscleik.model import TRUNK_JOINT
    from muscleik.statics import Statics

    m = Model(trunk=True)
    assert TRUNK_JOINT in m.joint_names and m.n == 21
    assert m.muscle_names[-2:] == ("trunk_extensor", "trunk_flexor")
    q = m.standing_posture()
    k = m.nq_root + m.index[TRUNK_JOINT] - m.n_root
    q[k] = 0.3  # lean forward: the extensor must hold the trunk
    st = m.evaluate(q)
    np.testing.assert_allclose(st.B[m.index[TRUNK_JOINT], -2:], [-0.05, 0.08], atol=1e-12)
    r = Statics(m).solve(st)
    assert r.feasible
    assert r.forces[-2] > 100.0 and r.forces[-1] < r.forces[-2]


def test_strength_factor_scales_every_muscle_in_the_mujoco_model_too(stand):
    weak = Model(strength=0.5)
    full = Model()
    np.testing.assert_allclose(weak.muscle.f0, 0.5 * full.muscle.f0)
    st = weak.evaluate(stand)
    d = mujoco.MjData(weak.m)
    d.qpos[:] = st.qpos
    d.act[:] = 1.0
    mujoco.mj_forward(weak.m, d)
    np.testing.assert_allclose(-d.actuator_force[weak.muscle_ids], st.f_max, rtol=1e-10, atol=1e-9)
    with pytest.raises(ModelError, match="strength"):
        Model(strength=0.0)
