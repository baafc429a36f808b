"""Bus drivers: one `Bus` interface, concrete drivers registered by name (see `bus.py`)."""

from muscleik.drivers.bus import (
    ActuatorInfo,
    ActuatorSpec,
    ActuatorState,
    Bus,
    BusError,
    CommandRangeError,
    CrcError,
    HardwareFault,
    NoReply,
    StatusError,
    TorqueStateError,
    available_buses,
    create_bus,
    register_bus,
)

__all__ = [
    "ActuatorInfo",
    "ActuatorSpec",
    "ActuatorState",
    "Bus",
    "BusError",
    "CommandRangeError",
    "CrcError",
    "HardwareFault",
    "NoReply",
    "StatusError",
    "TorqueStateError",
    "available_buses",
    "create_bus",
    "register_bus",
]
