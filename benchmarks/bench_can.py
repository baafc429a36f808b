"""CAN MIT command/reply round for 12 actuators on python-can's in-process virtual bus."""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np

N_ACTUATORS = 12
N_CYCLES = 2000


def _summary(samples_ms, **extra) -> dict:
    a = np.asarray(samples_ms, float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "n": int(a.size), **extra}


def _echo_baseline_ms(n_cycles: int) -> list[float]:
    """The same traffic against a bare python-can echo thread: the transport's own cost."""
    import can

    channel = f"bench-echo-{uuid.uuid4().hex[:8]}"
    host = can.Bus(interface="virtual", channel=channel)
    node = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            m = node.recv(timeout=0.05)
            if m is not None:
                node.send(can.Message(arbitration_id=0, data=bytes(m.data[:6]), is_extended_id=False))

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    data = bytes(8)
    out = []
    try:
        for _ in range(n_cycles):
            t = time.perf_counter()
            for i in range(1, N_ACTUATORS + 1):
                host.send(can.Message(arbitration_id=i, data=data, is_extended_id=False))
            for _ in range(N_ACTUATORS):
                host.recv(timeout=1.0)
            out.append((time.perf_counter() - t) * 1e3)
    finally:
        stop.set()
        th.join()
        host.shutdown()
        node.shutdown()
    return out


def can_cycle_ms(n_cycles: int = N_CYCLES) -> dict:
    """One `write_positions` (12 position commands sent, then 12 replies collected), in ms.

    CanMitBus against simulated AK80-9 nodes (sim.can) on the virtual bus, motor mode on.
    Adds the same round against a bare python-can echo thread as `baseline_echo_median`, and
    the 1 Mbit/s bus-time ceiling of the real bus for comparison.
    """
    from muscleik.drivers import ActuatorSpec, create_bus
    from muscleik.drivers import mit_codec as mc
    from muscleik.sim import start_twin

    acts = [ActuatorSpec(id=i, kp=30.0, kd=1.0) for i in range(1, N_ACTUATORS + 1)]
    out = []
    with start_twin("can-mit", acts) as twin:
        # A generous timeout: a scheduling hiccup of the node thread must not end the run.
        params = dict(twin.bus_params, reply_timeout_ms=200.0)
        with create_bus("can-mit", acts, **params) as bus:
            bus.sync_goal_to_present()
            bus.enable_torque()
            for k in range(n_cycles + 50):
                goal = np.full(N_ACTUATORS, 0.2 * np.sin(k * 0.01))
                t = time.perf_counter()
                bus.write_positions(goal)
                dt = (time.perf_counter() - t) * 1e3
                bus.read_state()  # returns the replies just collected: no traffic
                if k >= 50:  # warm-up
                    out.append(dt)
    base = _echo_baseline_ms(n_cycles)
    nominal = mc.cycle_bus_time_s(N_ACTUATORS, "mit6", worst_case_stuffing=False) * 1e3
    worst = mc.cycle_bus_time_s(N_ACTUATORS, "mit6") * 1e3
    med_base = float(np.median(base))
    return _summary(
        out,
        actuators=N_ACTUATORS,
        baseline_echo_median=med_base,
        ratio_to_baseline=float(np.median(out)) / med_base,
        bus_time_1mbps_ms=[round(nominal, 3), round(worst, 3)],
        max_rate_1mbps_hz=round(1e3 / worst, 1),
    )
