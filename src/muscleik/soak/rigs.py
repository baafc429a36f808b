"""What the loop campaigns run on: the shipped rigs' simulated twins and a stand-in for the IK.

The campaigns measure the path from the input to the bus (inputs, watchdog, safety, mapping,
drivers, fault handling), not the IK, whose cost (tens of ms per step on this model) would
leave a few runs per minute. `StandInSolver` therefore maps the pelvis target to joint angles by
a fixed linear rule (knees and hips bend as the pelvis goes down) and checks every target it
is given, as the IK would receive it: `unchecked` counts targets that reached it without
passing the input's validation (non-finite values, offsets beyond the UDP limit...).
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np

from muscleik.targets import SolveResult, Targets

MAX_OFFSET_M = 0.5  # the UDP input's own limit, checked here independently


class StandInSolver:
    """Joint angles linear in the pelvis offset (see module docstring)."""

    def __init__(self, human_joints):
        self.joint_names = tuple(human_joints)
        self.steps = 0
        self.unchecked = 0

    def _posture(self, p) -> dict:
        x, y, z = (0.0 if not math.isfinite(v) else float(v) for v in p)
        j = {h: 0.0 for h in self.joint_names}
        for s, sign in (("r", 1), ("l", -1)):
            j[f"knee_angle_{s}"] = 0.2 - 3.0 * z
            j[f"hip_flexion_{s}"] = 0.1 - 1.5 * z + 1.0 * x
            j[f"ankle_angle_{s}"] = 1.0 * z
            j[f"hip_adduction_{s}"] = sign * 1.5 * y
        return {h: v for h, v in j.items() if h in self.joint_names}

    def reset(self) -> SolveResult:
        self.steps = 0
        return SolveResult(self._posture((0.0, 0.0, 0.0)))

    def step(self, targets: Targets) -> SolveResult:
        self.steps += 1
        if not valid_target(targets):
            self.unchecked += 1
        return SolveResult(self._posture(np.asarray(targets.pelvis_offset, float)))


def valid_target(t: Targets) -> bool:
    """What a target must be when it reaches the IK (independent of the input's validator)."""
    p = np.asarray(t.pelvis_offset, float)
    if p.shape != (3,) or np.isinf(p).any() or np.isnan(p).all() or np.nanmax(np.abs(p)) > MAX_OFFSET_M:
        return False
    if t.pelvis_rpy is not None:
        r = np.asarray(t.pelvis_rpy, float)
        if r.shape != (3,) or not np.all(np.isfinite(r)) or np.max(np.abs(r)) > math.pi:
            return False
    for v in (t.feet or {}).values():
        v = np.asarray(v, float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            return False
    return not t.estop


def resources() -> dict[str, int]:
    """Threads, open file descriptors and child processes of this process, now."""
    children = 0
    me = str(os.getpid())
    try:
        for pid in os.listdir("/proc"):
            if pid.isdigit():
                try:
                    with open(f"/proc/{pid}/stat") as f:
                        fields = f.read().rsplit(")", 1)[1].split()
                    if fields[1] == me and fields[0] != "Z":
                        children += 1
                except OSError:
                    pass
    except OSError:
        pass
    try:
        fds = len(os.listdir("/proc/self/fd"))
    except OSError:
        fds = -1
    return {"threads": threading.active_count(), "fds": fds, "processes": children}
