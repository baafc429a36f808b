import json

from muscleik.cli import main


def test_statics_json_keys(capsys):
    assert main(["statics", "--pose", "stand", "--load", "chest=10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("feasible", "residual", "total_mass_kg", "grf_vertical_n", "top_muscles", "solve_ms"):
        assert key in out
    assert out["feasible"] is True
    assert abs(out["total_mass_kg"] - 85.0) < 0.1
    assert abs(sum(out["grf_vertical_n"].values()) - out["total_mass_kg"] * 9.81) < 0.005 * out["total_mass_kg"] * 9.81
    assert len(out["top_muscles"]) == 10


def test_statics_bad_load_is_a_clear_error(capsys):
    assert main(["statics", "--load", "elbow=3"]) == 2
    assert "unknown segment 'elbow'" in capsys.readouterr().err


def test_bench_only_subset(capsys):
    assert main(["bench", "--only", "model_eval_ms", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"model_eval_ms"}
    assert out["model_eval_ms"]["n"] >= 300 and out["model_eval_ms"]["median"] > 0


def test_bench_unknown_key(capsys):
    assert main(["bench", "--only", "nope"]) == 2


def test_statics_external_force_changes_the_ground_force(capsys):
    assert main(["statics", "--force", "pelvis=0,0,-100", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # A 100 N push down on the pelvis adds 100 N to what the feet carry.
    assert abs(sum(out["grf_vertical_n"].values()) - (out["total_mass_kg"] * 9.81 + 100)) < 1.0
    assert main(["statics", "--force", "pelvis=0,0"]) == 2
    assert "three components" in capsys.readouterr().err


def test_statics_squat_depth_checked(capsys):
    from muscleik.cli import main

    assert main(["statics", "--pose", "squat", "--depth", "5"]) == 2
    assert "--depth 5: no squat with the feet flat" in capsys.readouterr().err
    for bad in ("nan", "-0.1", "inf"):
        assert main(["statics", "--pose", "squat", "--depth", bad]) == 2
        assert "--depth" in capsys.readouterr().err


def test_statics_squat_warns_about_joints_past_the_model_limits(capsys):
    import json

    from muscleik.cli import main
    from muscleik.model import Model

    main(["statics", "--pose", "squat", "--json"])
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    # independent oracle: the model file's own range of the ankle joint
    m = Model()
    hi = float(m.m.jnt_range[m.m.joint("ankle_angle_r").id][1])
    ankle = [w for w in out["warnings"] if w.startswith("ankle_angle_r")]
    assert ankle and f"{hi:.3f}" in ankle[0] and "warning: ankle_angle_r" in cap.err
