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

    # Each model with its default geometry (what a user gets), and MyoLeg with the exact paths too:
    # the abdomen model's fit may be refused (then it runs on MuJoCo's exact paths), and the ratio
    # at equal geometry separates the cost of the three lumbar coordinates from that of the paths.
    models = {"myolegs": Model("myolegs"), "myolegs_abdomen": Model("myolegs_abdomen"),
              "myolegs_exact": Model("myolegs", geometry="exact")}
    iks = {name: IK(m, IKConfig(criterion="muscle")) for name, m in models.items()}
    times: dict[str, list] = {name: [] for name in iks}
    for k in range(N_STEPS):
        # A slow squat down and up: ≈ 1 mm of pelvis travel per step.
        depth = 0.15 * (1 - np.cos(2 * np.pi * k / N_STEPS)) / 2
        for name, ik in iks.items():
            target = ik.pelvis0 + np.array([0.0, 0.0, -depth])
            t0 = time.perf_counter()
            ik.advance(target)  # one step, taken, as the loop does (as ik_step_ms times it)
            times[name].append((time.perf_counter() - t0) * 1e3)
    base = float(np.median(times["myolegs"]))
    exact = float(np.median(times["myolegs_exact"]))
    abd = float(np.median(times["myolegs_abdomen"]))
    return summarise(times["myolegs_abdomen"], ratio_to_myolegs=abd / base, myolegs_median=base,
                     geometry={n: m.geometry for n, m in models.items()},
                     ratio_to_myolegs_same_geometry=abd / exact if models["myolegs_abdomen"].geometry == "exact"
                     else abd / base, myolegs_exact_median=exact)
