"""IK: tasks met, constraints respected, bad targets handled, the step is the QP's optimum."""

import numpy as np
import pytest
import quadprog
from scipy.spatial import ConvexHull

from muscleik import experiments as ex
from muscleik.ik import IK, IKConfig, make_loop_solver, solve_step, stack_qp, step_bounds
from muscleik.targets import Targets


@pytest.fixture(scope="module")
def ik(model):
    return IK(model, IKConfig())


def _inside_polygon(st, mask, p, tol=1e-6):
    hull = ConvexHull(st.contact_pos[mask, :2])
    return np.all(hull.equations[:, :2] @ p + hull.equations[:, 2] <= tol)


@pytest.mark.parametrize("criterion", ["muscle", "min_norm", "weighted"])
def test_solve_meets_tasks_and_respects_constraints(model, criterion):
    ik = IK(model, IKConfig(criterion=criterion))
    target = ik.pelvis0 + np.array([0.0, 0.0, -0.04])
    r = ik.solve(target)
    assert np.isfinite(r.q).all()
    assert r.pelvis_error < 1e-3, r.status
    assert r.toe_drift < 1e-4
    st = r.state
    assert st.contact_pos[:, 2].min() > -1e-5  # nothing below the floor
    mask = ik.statics.contact_mask(st)
    assert _inside_polygon(st, mask, st.com[:2])
    qj = r.q[model.nq_root:]
    assert np.all(qj >= model.lower[model.n_root:] - 1e-9) and np.all(qj <= model.upper[model.n_root:] + 1e-9)
    if criterion == "muscle":
        assert r.statics.feasible


def _qp_oracle(ik, criterion):
    """Build one step's QP and solve it with quadprog (a second, primal active-set solver)."""
    ik.reset()
    ctx = ik.context(ik.q)
    if criterion != ik.config.criterion:
        from dataclasses import replace

        ctx = replace(ctx, config=replace(ik.config, criterion=criterion))
    target = ik.pelvis0 + np.array([0.0, 0.0, -0.01])
    tasks = ik.tasks_for(target)
    cons = ik.constraints() if criterion == "muscle" else ik.constraints()[:2]
    step = solve_step(ctx, tasks, cons)
    from muscleik.ik import criterion_hessian

    H = criterion_hessian(ctx)
    lo, hi = step_bounds(ctx)
    con_rows = []
    heel = np.array([c.kind == "heel" for c in ik.model.contacts])
    for c in cons:
        G, h = c.rows(ctx)
        if c.name == "floor":
            # quadprog cannot take constraints linearly dependent on the equalities: the floor rows
            # of the toes points repeat the toes-fixed task, so keep only the heel rows here.
            G, h = G[heel], h[heel]
        con_rows.append((c, G, h))
    Hs, f, A, bu, bl, sense, neq = stack_qp(H, lo, hi, [(t, *t.rows(ctx)) for t in tasks], con_rows,
                                            step.scale, set(step.dropped), step.soft_pelvis)
    n = H.shape[0]
    ineq = A[neq:]
    C = np.hstack([A[:neq].T, -ineq.T, np.eye(n), -np.eye(n)])
    b = np.concatenate([bu[n:n + neq], -bu[n + neq:] - 1e-9, lo - 1e-9, -hi - 1e-9])
    x = quadprog.solve_qp(Hs, -f, C, b, meq=neq)[0]
    return step, x, H


@pytest.mark.parametrize("criterion", ["muscle", "min_norm"])
def test_step_is_the_qp_optimum_per_a_second_solver(model, criterion):
    ik = IK(model, IKConfig(criterion="muscle"))
    step, x, H = _qp_oracle(ik, criterion)
    assert not step.soft_pelvis
    # Compare the objective values and the minimisers (the QP is strictly convex).
    assert step.dtheta @ H @ step.dtheta == pytest.approx(x @ H @ x, rel=1e-5, abs=1e-12)
    np.testing.assert_allclose(step.dtheta, x, atol=1e-6)


def test_min_norm_without_active_inequalities_is_the_pseudo_inverse(model):
    ik = IK(model, IKConfig(criterion="min_norm"))
    ctx = ik.context(ik.q)
    target = ik.pelvis0 + np.array([0.0, 0.0, -0.005])
    tasks = ik.tasks_for(target)
    step = solve_step(ctx, tasks, [])
    J = np.vstack([t.rows(ctx)[0] for t in tasks])
    e = np.concatenate([t.rows(ctx)[1] for t in tasks])
    np.testing.assert_allclose(step.dtheta, np.linalg.pinv(J) @ e, atol=1e-9)


def test_unreachable_target_returns_best_feasible_posture(model):
    ik = IK(model, IKConfig(criterion="min_norm"))
    r = ik.solve(ik.pelvis0 + np.array([0.0, 0.0, -1.5]), max_iter=80)
    assert "not met" in r.status
    assert np.isfinite(r.q).all()
    qj = r.q[model.nq_root:]
    assert np.all(qj >= model.lower[model.n_root:] - 1e-9) and np.all(qj <= model.upper[model.n_root:] + 1e-9)
    assert r.toe_drift < 2e-3
    assert r.state.contact_pos[:, 2].min() > -1e-4


@pytest.mark.parametrize("bad", [np.array([np.nan] * 3), np.array([0.0, np.inf, 0.0]), np.array([1.0, 2.0])])
def test_nan_or_inf_target_is_refused_without_moving(model, bad):
    ik = IK(model, IKConfig(criterion="min_norm"))
    q0 = ik.q.copy()
    r = ik.solve(bad if bad.shape == (3,) else bad)
    assert "invalid target" in r.status
    np.testing.assert_array_equal(r.q, q0)


def test_track_warm_start_equals_cold_solves(model):
    cfg = IKConfig()
    ik = IK(model, cfg)
    targets = [ik.pelvis0 + np.array([0, 0, -0.01 * k]) for k in (1, 2, 3)]
    warm = ik.track(targets)
    # Cold: a fresh solver (no warm-start data) from the previous frame's posture, every frame.
    prev = ik.q0
    for k, t in enumerate(targets):
        cold_ik = IK(model, cfg, q0=ik.q0)
        cold_ik.reset(prev)
        cold_ik.toes = ik.toes
        cold = cold_ik.solve(t)
        # Same posture up to the solver tolerances (the statics' active set and the IK's stopping
        # test can tip one iteration either way; 1e-4 rad is far below the 2e-4 m stopping test).
        np.testing.assert_allclose(cold.q, warm[k].q, atol=1e-4)
        prev = cold.q


def test_short_squat_invariants(model):
    run = ex.run_experiment("squat", depth=0.05, step=0.01, config=IKConfig(), model=model)
    s = ex.summary(run)
    assert s["frames"] == 6
    assert s["toe_drift_m"] <= 0.002
    assert s["com_in_polygon_all_frames"]
    assert s["max_bound_violation"] <= 0.01
    assert s["pelvis_error_m"] <= 0.002
    assert all(np.isfinite(f.q).all() for f in run.frames)
    for key in ("heel_rise_m", "heel_lift_pelvis_drop_m", "heel_lift_ankle_deg", "ankle_limit_deg", "com_ap_m",
                "toe_drift_m", "pelvis_error_m", "max_bound_violation", "frames", "criterion", "load_kg",
                "ik_step_ms_median"):
        assert key in s


def test_loop_solver_protocol(model):
    solver = make_loop_solver("min_norm", model=model)
    start = solver.reset()
    assert set(start.joints) == set(model.joint_names)
    r = solver.step(Targets(pelvis_offset=np.array([0.0, 0.0, -0.003])))
    assert r.status == "ok" and all(np.isfinite(list(r.joints.values())))
    assert r.joints["knee_angle_r"] > start.joints["knee_angle_r"]
    bad = solver.step(Targets(pelvis_offset=np.array([np.inf, 0, 0])))
    assert "invalid" in bad.status and bad.joints == r.joints


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="criterion"):
        IKConfig(criterion="magic")


def test_goal_with_pelvis_pose_and_segment_targets_is_met(model, stand):
    from muscleik.ik import Goal

    # Targets from a known, statically possible posture (forward kinematics of an IK result).
    ref = IK(model, IKConfig(criterion="weighted"))
    q_true = ref.solve(ref.pelvis0 + np.array([0.01, 0.0, -0.03])).q
    st = model.evaluate(q_true, bodies=("pelvis", "toes_r", "toes_l", "calcn_r"))
    feet = {s: (st.body_pos[f"toes_{s}"], st.body_mat[f"toes_{s}"]) for s in ("r", "l")}
    # Pelvis pose + both toes poses: 18 of the 20 coordinates; the heels' freedom is left.
    ik = IK(model, IKConfig(criterion="min_norm"))
    r = ik.solve(Goal(st.body_pos["pelvis"], st.body_mat["pelvis"], feet), max_iter=80)
    assert r.pelvis_error < 1e-3 and r.toe_drift < 1e-3, r.status
    got = model.evaluate(r.q, bodies=("pelvis",))
    np.testing.assert_allclose(got.body_mat["pelvis"], st.body_mat["pelvis"], atol=1e-3)
    # Pelvis position + toes + the right heel segment's position.
    ik.reset()
    r = ik.solve(Goal(st.body_pos["pelvis"], None, feet, {"calcn_r": (st.body_pos["calcn_r"], None)}), max_iter=80)
    assert r.pelvis_error < 1e-3 and r.toe_drift < 1e-3, r.status
    got = model.evaluate(r.q, bodies=("calcn_r",))
    assert np.linalg.norm(got.body_pos["calcn_r"] - st.body_pos["calcn_r"]) < 1e-3
    with pytest.raises(Exception, match="unknown segment"):
        ik.solve(Goal(st.body_pos["pelvis"], segments={"wing": (np.zeros(3), None)}))


def test_complementarity_keeps_loaded_heels_on_the_floor(model):
    ik = IK(model, IKConfig(contact_complementarity=True))
    ctx = ik.context(ik.q)
    heel = [i for i, c in enumerate(model.contacts) if c.kind == "heel"]
    assert (ctx.statics.contact_forces[heel, 2] > 1.0).all()  # standing: the heels carry force
    step = solve_step(ctx, ik.tasks_for(ik.pelvis0 + np.array([0, 0, -0.005])), ik.constraints())
    dz = ctx.st.J_contact[heel, 2, :] @ step.dtheta
    assert (dz <= 1e-6).all()


def test_loop_solver_follows_feet_and_pelvis_orientation_targets(model):
    solver = make_loop_solver("min_norm", model=model)
    solver.reset()
    toes_r = solver.ik.toes["r"][0]
    goal = Targets(pelvis_offset=np.array([0.0, 0.0, -0.01]), pelvis_rpy=np.array([0.0, 0.0, 0.03]),
                   feet={"right": toes_r + np.array([0.0, 0.0, 0.0])})
    for _ in range(20):
        r = solver.step(goal)
    st = model.evaluate(solver.ik.q, bodies=("pelvis", "toes_r"))
    assert np.linalg.norm(st.body_pos["toes_r"] - toes_r) < 1e-3
    yaw = np.arctan2(st.body_mat["pelvis"][1, 0], st.body_mat["pelvis"][0, 0]) - np.arctan2(
        solver.ik.pelvis_mat0[1, 0], solver.ik.pelvis_mat0[0, 0])
    assert yaw == pytest.approx(0.03, abs=2e-3), r.status
    bad = solver.step(Targets(feet={"right": np.array([np.nan, 0, 0])}))
    assert "invalid" in bad.status


def test_reused_sensitivity_stays_close_to_the_exact_steps(model):
    exact = IK(model, IKConfig())
    lagged = IK(model, IKConfig(sensitivity_every=4))
    for k in range(1, 4):
        t = exact.pelvis0 + np.array([0.0, 0.0, -0.002 * k])
        qa, _, _ = exact.step(t)
        exact.q = qa
        qb, _, _ = lagged.step(t)
        lagged.q = qb
    assert lagged._sens_cache is not None and lagged._sens_cache[0] == 3  # computed once, reused twice
    assert np.abs(model.difference(exact.q, lagged.q)).max() < 0.02


def test_a_step_that_would_lift_the_toes_is_shortened_or_refused(model, monkeypatch):
    import muscleik.ik as ikmod

    ik = IK(model, IKConfig(criterion="min_norm"))
    real = ikmod.solve_step

    def reckless(ctx, tasks, cons):
        sr = real(ctx, tasks, cons)
        sr.dtheta = sr.dtheta.copy()
        sr.dtheta[model.index["knee_angle_r"]] += 0.4  # far outside what the toes task allows
        return sr

    monkeypatch.setattr(ikmod, "solve_step", reckless)
    q, sr, _ = ik.step(ik.pelvis0 + np.array([0, 0, -0.005]))
    st = model.evaluate(q, bodies=("toes_r", "toes_l"))
    assert np.linalg.norm(st.body_pos["toes_r"] - ik.toes["r"][0]) <= IK.HARD_TOL
    assert "shortened" in sr.status or "refused" in sr.status


def test_last_resort_polygon_counts_points_near_the_floor(model):
    from muscleik.ik import SupportPolygon

    ik = IK(model, IKConfig(criterion="min_norm"))
    q = ik.q.copy()
    q[2] += 0.004  # the whole body 4 mm up: no point is in contact, all are near the floor
    ctx = ik.context(q)
    assert not ctx.mask.any()
    assert SupportPolygon().rows(ctx)[0].shape[0] == 0  # no contact set, no polygon
    G, h = SupportPolygon(near=0.01).rows(ctx)
    assert G.shape[1] == model.n and len(h) >= 4
    assert (h > 0).all()  # the standing COM is inside the feet's hull
