"""Model evaluation, static optimisation and sensitivity timings over ≥ 300 postures."""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np

N_POSTURES = 300


def summarise(samples_ms, **extra) -> dict:
    a = np.asarray(samples_ms, float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "n": int(a.size), **extra}


@lru_cache(maxsize=1)
def _setup():
    """A model and a path of N_POSTURES neighbouring postures (a slow squat with some sway)."""
    from muscleik.model import Model

    model = Model()
    q0 = model.standing_posture()
    q1 = model.squat_posture(0.12)
    qs = []
    for k in range(N_POSTURES):
        t = k / (N_POSTURES - 1)
        dq = model.difference(q1, q0) * t
        dq[model.index["hip_adduction_r"]] += 0.02 * np.sin(6 * np.pi * t)
        dq[model.index["hip_adduction_l"]] -= 0.02 * np.sin(6 * np.pi * t)
        qs.append(model.integrate(q0, dq))
    return model, qs


def model_eval_ms() -> dict:
    model, qs = _setup()
    out = []
    for q in qs:
        t = time.perf_counter()
        model.evaluate(q)
        out.append((time.perf_counter() - t) * 1e3)
    return summarise(out)


def _statics(warm: bool) -> dict:
    from muscleik.statics import Statics

    model, qs = _setup()
    s = Statics(model)
    states = [model.evaluate(q) for q in qs]
    out = []
    infeasible = 0
    for st in states:
        t = time.perf_counter()
        r = s.solve(st, warm=warm)
        out.append((time.perf_counter() - t) * 1e3)
        infeasible += not r.feasible
    return summarise(out, infeasible=infeasible)


def static_opt_cold_ms() -> dict:
    return _statics(False)


def static_opt_warm_ms() -> dict:
    return _statics(True)


def sensitivity_ms() -> dict:
    from muscleik.statics import Statics

    model, qs = _setup()
    s = Statics(model)
    out = []
    for q in qs[:: max(1, len(qs) // 300)]:
        st = model.evaluate(q)
        r = s.solve(st)
        t = time.perf_counter()
        s.sensitivity(q, r, st)
        out.append((time.perf_counter() - t) * 1e3)
    return summarise(out)
