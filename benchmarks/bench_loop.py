"""Control-loop tick time on 12 emulated Dynamixel servos (the shipped `dynamixel_leg` rig).

Each run drives the emulated bus (its own process on a pseudo-terminal, the real dynamixel-sdk
on this side) through the whole tick: input, IK step, rig mapping, safety, sync write, sync read,
CSV recording. The IK is `muscleik.ik.make_loop_solver` when importable; otherwise a fixed
posture stands in and the result says so (`solver`), so the figure is then the loop's own cost.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from muscleik.drivers import create_bus
from muscleik.inputs import open_input
from muscleik.loop import ControlLoop, LoopOptions
from muscleik.rig import load_rig
from muscleik.sim import start_twin
from muscleik.targets import SolveResult, Targets


class _FixedPosture:
    """Stand-in when the IK is not installed: returns the start posture every step."""

    def __init__(self, names):
        self.joint_names = tuple(names)

    def reset(self) -> SolveResult:
        return SolveResult({h: 0.0 for h in self.joint_names})

    def step(self, targets: Targets) -> SolveResult:
        return self.reset()


def _solver(rate_hz: float, names):
    try:
        from muscleik.ik import make_loop_solver
    except ImportError:
        return _FixedPosture(names), "fixed posture (muscleik.ik not available)"
    return make_loop_solver(criterion="muscle", rate_hz=rate_hz), "muscleik.ik make_loop_solver(muscle)"


def _bench(rate_hz: float, duration_s: float) -> dict:
    rig = load_rig("dynamixel_leg", calibration=False)
    specs = rig.actuator_specs()
    solver, solver_name = _solver(rate_hz, rig.human_joints)
    with tempfile.TemporaryDirectory() as tmp, start_twin("dynamixel", specs, []) as twin:
        bus = create_bus("dynamixel", specs, **{**rig.bus.params, **twin.bus_params})
        opts = LoopOptions(rate_hz=rate_hz, duration_s=duration_s, record=Path(tmp) / "bench.csv",
                           startup_speed=1.0, handle_signals=False)
        stats = ControlLoop(rig, bus, solver, open_input("trajectory:squat"), opts).run()
    t = stats["tick_ms"]
    return {
        "median": t["median"], "p99": t["p99"], "max": t["max"], "n": stats["ticks"],
        "rate_hz": stats["rate_hz"], "target_rate_hz": rate_hz, "overruns": stats["overruns"],
        "ik_ms_median": stats["ik_ms"]["median"], "ik_ms_p99": stats["ik_ms"]["p99"],
        "solver": solver_name, "servos": len(specs), "bus": "dynamixel (emulated servos on a pty)",
        "duration_s": duration_s, "unit": "ms",
        # a fault (e.g. a reply timeout on an overloaded machine) ends the run early; say so
        "faults": stats["faults"], "stop_reason": stats["stop_reason"],
    }


def loop_200hz_tick_ms(duration_s: float = 20.0) -> dict:
    """Tick time (ms) of the loop at 200 Hz, 12 emulated servos, with achieved rate and overruns."""
    return _bench(200.0, duration_s)


def loop_500hz_tick_ms(duration_s: float = 20.0) -> dict:
    """Tick time (ms) of the loop at 500 Hz (target: sustained, p99 <= 2 ms)."""
    return _bench(500.0, duration_s)
