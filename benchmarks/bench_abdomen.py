"""IK step on `myolegs_abdomen` (MyoLeg with the lumbar spine) against `myolegs`, same run.

The two models take turns step by step on the same slow squat, so a load change on the machine
affects both alike; the ratio is the figure to compare (the embedded default may change only if
the abdomen model slows the step by no more than 25 %).
"""

from __future__ import annotations

import time

import numpy as np

from muscleik.benchmarks.bench_core import summarise

N_STEPS = 300


def ik_step_abdomen_ms() -> dict:
    from muscleik.ik import IK, IKConfig
    from muscleik.model import Model

    iks = {name: IK(Model(name), IKConfig(criterion="muscle")) for name in ("myolegs", "myolegs_abdomen")}
    times: dict[str, list] = {name: [] for name in iks}
    for k in range(N_STEPS):
        # A slow squat down and up: ≈ 1 mm of pelvis travel per step.
        depth = 0.15 * (1 - np.cos(2 * np.pi * k / N_STEPS)) / 2
        for name, ik in iks.items():
            target = ik.pelvis0 + np.array([0.0, 0.0, -depth])
            t0 = time.perf_counter()
            q, _, _ = ik.step(target)
            times[name].append((time.perf_counter() - t0) * 1e3)
            ik.q = q
    base = float(np.median(times["myolegs"]))
    return summarise(times["myolegs_abdomen"], ratio_to_myolegs=float(np.median(times["myolegs_abdomen"]) / base),
                     myolegs_median=base)
