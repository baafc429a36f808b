"""Offline retargeting speed: frames per second on a generated marker clip (a slow squat, 100 Hz).

The clip's markers are the model's own sites at postures between standing and a squat, written
as a TRC file and read back, so the whole path (reader, map, scaling, goals, IK track) is timed.
The unit of `median`/`p99` is frames/s (p99 is the 1st percentile of per-frame rates, i.e. the
slow tail); `min_norm_fps` is the same clip with the pseudo-inverse criterion.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

N_FRAMES = 200
RATE_HZ = 100.0


def _clip(model, path: Path) -> None:
    from muscleik.retarget.mapping import load_mapping, model_landmarks
    from muscleik.retarget.readers import write_trc

    q0, q1 = model.standing_posture(), model.squat_posture(0.10)
    mapping = load_mapping("plug_in_gait")
    pts = {n: [] for n in mapping.landmarks}
    for k in range(N_FRAMES):
        u = 0.5 - 0.5 * np.cos(2 * np.pi * k / (N_FRAMES - 1))
        q = model.integrate(q0, model.difference(q1, q0) * u)
        q[2] += max(0.0, -model.evaluate(q).contact_pos[:, 2].min())
        for n, p in model_landmarks(model, q, mapping).items():
            pts[n].append(p)
    write_trc(path, {n: np.array(v) for n, v in pts.items()}, RATE_HZ, "mm")


def _run(model, path: Path, criterion: str) -> tuple[float, np.ndarray, dict]:
    from muscleik.retarget.core import Progress, RetargetOptions, retarget

    stamps = []

    class Clock(Progress):
        def __call__(self, k):
            stamps.append(time.perf_counter())

    import muscleik.retarget.core as core

    saved = core.Progress
    core.Progress = Clock  # per-frame time stamps through the progress hook
    try:
        t0 = time.perf_counter()
        res = retarget(path, model, RetargetOptions(criterion=criterion, plot=False))
        wall = time.perf_counter() - t0
    finally:
        core.Progress = saved
    dt = np.diff(np.asarray(stamps))
    return wall, dt, res.summary()


def retarget_fps() -> dict:
    from muscleik.model import Model

    model = Model()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "squat.trc"
        _clip(model, path)
        _, dt_m, sm = _run(model, path, "muscle")
        _, dt_n, sn = _run(model, path, "min_norm")
    rate = 1.0 / dt_m[dt_m > 0]
    rate_n = 1.0 / dt_n[dt_n > 0]
    return {
        "median": float(np.median(rate)), "p99": float(np.percentile(rate, 1)), "n": int(sm["frames"]),
        "unit": "frames/s",
        "overall_fps": sm["frames_per_s"],
        "min_norm_fps": sn["frames_per_s"], "min_norm_median_fps": float(np.median(rate_n)),
        "target_fps": 500.0, "frames_not_ok": sm["frames_not_ok"], "criterion": "muscle",
        "clip": f"generated squat, {N_FRAMES} frames at {RATE_HZ:g} Hz, plug_in_gait markers",
    }
