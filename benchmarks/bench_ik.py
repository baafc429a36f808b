"""IK step timings: the full muscle step and the min-norm step, measured in the same run."""

from __future__ import annotations

import time

import numpy as np

from muscleik.benchmarks.bench_core import summarise

N_STEPS = 300


def _steps(criterion: str) -> list:
    from muscleik.ik import IK, IKConfig
    from muscleik.model import Model

    model = Model()
    ik = IK(model, IKConfig(criterion=criterion))
    out = []
    target0 = ik.pelvis0.copy()
    for k in range(N_STEPS):
        # A slow squat down and up: ≈ 1 mm of pelvis travel per step.
        depth = 0.15 * (1 - np.cos(2 * np.pi * k / N_STEPS)) / 2
        target = target0 + np.array([0.0, 0.0, -depth])
        # One step and taking it (the IK reuses the state its step check evaluated, as the
        # control loop does).
        t0 = time.perf_counter()
        ik.advance(target)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _breakdown(criterion: str = "muscle") -> dict:
    """Median time of each part of a muscle step (ms): where the time goes."""
    from muscleik.ik import IK, IKConfig
    from muscleik.model import Model

    model = Model()
    ik = IK(model, IKConfig(criterion=criterion))
    rows = {"model_eval": [], "statics": [], "sensitivity": [], "qp": []}
    for k in range(60):
        q = ik.q
        t0 = time.perf_counter()
        st = model.evaluate(q, bodies=ik._bodies())
        t1 = time.perf_counter()
        mask = ik.statics.contact_mask(st)
        res = ik.statics.solve(st, mask)
        t2 = time.perf_counter()
        ik.statics.sensitivity(q, res, st)
        t3 = time.perf_counter()
        sr = ik.advance(ik.pelvis0 + np.array([0, 0, -0.001 * k]))
        rows["model_eval"].append((t1 - t0) * 1e3)
        rows["statics"].append((t2 - t1) * 1e3)
        rows["sensitivity"].append((t3 - t2) * 1e3)
        rows["qp"].append(sr.qp_ms)
    return {k: float(np.median(v)) for k, v in rows.items()}


def ik_step_ms() -> dict:
    muscle = _steps("muscle")
    base = _steps("min_norm")
    ratio = float(np.median(muscle) / np.median(base))
    return summarise(muscle, ratio_to_min_norm=ratio, breakdown_ms=_breakdown())


def min_norm_step_ms() -> dict:
    return summarise(_steps("min_norm"))
