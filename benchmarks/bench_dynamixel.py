"""Cycle time of the Dynamixel path: one sync write + one sync read of 12 servos through the emulator.

The driver (dynamixel-sdk underneath) talks to the emulator over a pty; `dxl_cycle_thread_ms`
runs the emulator in a thread of this process, `dxl_cycle_process_ms` in its own process.
"""

from __future__ import annotations

import time

import numpy as np

N_SERVOS = 12
CYCLES = 2000
WARMUP = 100


def _cycle_ms(mode: str, cycles: int = CYCLES) -> dict:
    from muscleik.drivers import ActuatorSpec, create_bus
    from muscleik.sim import start_twin

    acts = [ActuatorSpec(i, max_velocity=6.0) for i in range(1, N_SERVOS + 1)]
    with start_twin("dynamixel", acts, mode=mode) as twin:
        scheduling = twin.scheduling
        with create_bus("dynamixel", acts, timeout_ms=50.0, signal_handlers=False, **twin.bus_params) as bus:
            bus.configure()  # return delay time 0
            bus.sync_goal_to_present()
            bus.enable_torque()
            times = np.empty(cycles)
            goal = np.zeros(N_SERVOS)
            for k in range(WARMUP + cycles):
                goal[:] = 0.3 * np.sin(k * 0.01)
                t0 = time.perf_counter()
                bus.write_positions(goal)
                bus.read_state()
                if k >= WARMUP:
                    times[k - WARMUP] = time.perf_counter() - t0
    ms = times * 1e3
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "n": int(cycles),
            "servos": N_SERVOS, "mode": mode, "max": float(ms.max()), "emulator_scheduling": scheduling}


def dxl_cycle_thread_ms() -> dict:
    """Sync write + sync read of 12 servos, emulator in a thread (ms)."""
    return _cycle_ms("thread")


def dxl_cycle_process_ms() -> dict:
    """Sync write + sync read of 12 servos, emulator in its own process (ms)."""
    return _cycle_ms("process")
