"""Dynamixel X-series control tables as data: model number -> model, field name -> (address, size, unit).

Values follow the ROBOTIS e-Manual for Protocol 2.0 firmware. Addresses below 64 are the EEPROM
area (writable only while torque is off). `unit` is the size of one raw count in the unit named
by the field's `unit_name`; the driver converts with these numbers and nowhere else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

EEPROM_END = 64  # addresses < 64 are locked while torque is on

# X-series units (e-Manual): the one definition the driver, the emulator and the tables share.
TICKS_PER_REV = 4096  # position counts per revolution; tick 2048 is the centre (0 rad)
RPM_PER_VELOCITY_UNIT = 0.229  # velocity and profile velocity counts, rev/min
RPM2_PER_ACCELERATION_UNIT = 214.577  # profile acceleration counts, rev/min^2
AMPS_PER_CURRENT_UNIT = 2.69e-3  # current counts (XM/XH series), A
RAD_PER_TICK = 2 * math.pi / TICKS_PER_REV
RADS_PER_VELOCITY_UNIT = RPM_PER_VELOCITY_UNIT * 2 * math.pi / 60
RADS2_PER_ACCELERATION_UNIT = RPM2_PER_ACCELERATION_UNIT * 2 * math.pi / 3600


@dataclass(frozen=True)
class Field:
    """One control table entry. `signed` for two's-complement values; `access` "R" or "RW"."""

    address: int
    size: int
    unit: float = 1.0
    unit_name: str = ""
    access: str = "RW"
    signed: bool = False
    default: int = 0


def _x_series(current_limit: int, velocity_limit: int, pos_p: int, pos_d: int, vel_i: int, vel_p: int) -> dict[str, Field]:
    R = "R"
    return {
        "model_number": Field(0, 2, access=R),
        "model_information": Field(2, 4, access=R),
        "firmware_version": Field(6, 1, access=R, default=48),
        "id": Field(7, 1, default=1),
        "baud_rate": Field(8, 1, default=1),
        "return_delay_time": Field(9, 1, 2e-6, "s", default=250),
        "drive_mode": Field(10, 1),
        "operating_mode": Field(11, 1, default=3),
        "secondary_id": Field(12, 1, default=255),
        "protocol_type": Field(13, 1, default=2),
        "homing_offset": Field(20, 4, RAD_PER_TICK, "rad", signed=True),
        "moving_threshold": Field(24, 4, RADS_PER_VELOCITY_UNIT, "rad/s", default=10),
        "temperature_limit": Field(31, 1, 1.0, "degC", default=80),
        "max_voltage_limit": Field(32, 2, 0.1, "V", default=160),
        "min_voltage_limit": Field(34, 2, 0.1, "V", default=95),
        "pwm_limit": Field(36, 2, default=885),
        "current_limit": Field(38, 2, AMPS_PER_CURRENT_UNIT, "A", default=current_limit),
        "velocity_limit": Field(44, 4, RADS_PER_VELOCITY_UNIT, "rad/s", default=velocity_limit),
        "max_position_limit": Field(48, 4, RAD_PER_TICK, "rad", default=4095),
        "min_position_limit": Field(52, 4, RAD_PER_TICK, "rad", default=0),
        "startup_configuration": Field(60, 1),
        "shutdown": Field(63, 1, default=0b110100),
        "torque_enable": Field(64, 1),
        "led": Field(65, 1),
        "status_return_level": Field(68, 1, default=2),
        "registered_instruction": Field(69, 1, access=R),
        "hardware_error_status": Field(70, 1, access=R),
        "velocity_i_gain": Field(76, 2, default=vel_i),
        "velocity_p_gain": Field(78, 2, default=vel_p),
        "position_d_gain": Field(80, 2, default=pos_d),
        "position_i_gain": Field(82, 2),
        "position_p_gain": Field(84, 2, default=pos_p),
        "feedforward_2nd_gain": Field(88, 2),
        "feedforward_1st_gain": Field(90, 2),
        "bus_watchdog": Field(98, 1),
        "goal_pwm": Field(100, 2, signed=True, default=885),
        "goal_current": Field(102, 2, AMPS_PER_CURRENT_UNIT, "A", signed=True, default=current_limit),
        "goal_velocity": Field(104, 4, RADS_PER_VELOCITY_UNIT, "rad/s", signed=True),
        "profile_acceleration": Field(108, 4, RADS2_PER_ACCELERATION_UNIT, "rad/s^2"),
        "profile_velocity": Field(112, 4, RADS_PER_VELOCITY_UNIT, "rad/s"),
        "goal_position": Field(116, 4, RAD_PER_TICK, "rad", signed=True, default=2048),
        "realtime_tick": Field(120, 2, 1e-3, "s", access=R),
        "moving": Field(122, 1, access=R),
        "moving_status": Field(123, 1, access=R),
        "present_pwm": Field(124, 2, access=R, signed=True),
        "present_current": Field(126, 2, AMPS_PER_CURRENT_UNIT, "A", access=R, signed=True),
        "present_velocity": Field(128, 4, RADS_PER_VELOCITY_UNIT, "rad/s", access=R, signed=True),
        "present_position": Field(132, 4, RAD_PER_TICK, "rad", access=R, signed=True, default=2048),
        "velocity_trajectory": Field(136, 4, RADS_PER_VELOCITY_UNIT, "rad/s", access=R, signed=True),
        "position_trajectory": Field(140, 4, RAD_PER_TICK, "rad", access=R, signed=True),
        "present_input_voltage": Field(144, 2, 0.1, "V", access=R, default=120),
        "present_temperature": Field(146, 1, 1.0, "degC", access=R, default=30),
        "backup_ready": Field(147, 1, access=R),
        # Indirect addresses 1..28 (2 bytes each) at 168.., their data at 224..; the driver maps
        # the state it reads there so one sync read covers non-contiguous fields.
        "indirect_address_1": Field(168, 2, default=224),
        "indirect_data_1": Field(224, 1),
    }


OPERATING_MODES: dict[str, int] = {
    "current": 0,
    "velocity": 1,
    "position": 3,
    "extended_position": 4,
    "current_based_position": 5,
    "pwm": 16,
}


@dataclass(frozen=True)
class Model:
    """One servo model: name, model number, control table, size of the table in bytes, where
    its EEPROM area ends (addresses below are locked while torque is on), how many indirect
    address/data pairs it has (from `indirect_address_1` / `indirect_data_1`), its operating
    modes (name -> Operating Mode value). Everything the driver and the emulator need to know
    about a model is here: a new model is a new table."""

    name: str
    number: int
    fields: Mapping[str, Field]
    table_size: int = 256
    fast_sync_read: bool = True  # supported by X-series firmware v45 and later
    indirect_count: int = 28
    max_torque_nm: float = field(default=0.0, compare=False)
    eeprom_end: int = EEPROM_END
    operating_modes: Mapping[str, int] = field(default_factory=lambda: dict(OPERATING_MODES), compare=False)

    def __getitem__(self, name: str) -> Field:
        try:
            return self.fields[name]
        except KeyError:
            raise KeyError(f"{self.name} has no control table field {name!r}") from None

    @property
    def ticks_per_rev(self) -> int:
        """Position counts per revolution: one more than the largest position limit."""
        return self["max_position_limit"].default + 1

    @property
    def center_tick(self) -> int:
        """The position count of 0 rad (the middle of the range)."""
        return self.ticks_per_rev // 2

    @property
    def read_only(self) -> frozenset[int]:
        """Every address covered by a read-only field (writes there are access errors)."""
        return frozenset(a for f in self.fields.values() if f.access == "R" for a in range(f.address, f.address + f.size))

    def to_ticks(self, rad):
        """Position rad -> counts (float; the caller rounds), 0 rad at `center_tick`."""
        return rad / self["present_position"].unit + self.center_tick

    def to_rad(self, ticks):
        """Position counts -> rad."""
        return (ticks - self.center_tick) * self["present_position"].unit


MODELS_BY_NUMBER: dict[int, Model] = {
    1020: Model("XM430-W350", 1020, _x_series(1193, 200, 800, 0, 1920, 100), max_torque_nm=4.1),
    1120: Model("XM540-W270", 1120, _x_series(2047, 167, 800, 0, 1920, 100), max_torque_nm=10.6),
    1110: Model("XH540-W270", 1110, _x_series(2047, 167, 800, 0, 1920, 100), max_torque_nm=10.6),
    1060: Model("XL430-W250", 1060, _x_series(1193, 265, 640, 4000, 1000, 100), max_torque_nm=1.5),
    1090: Model("2XL430-W250", 1090, _x_series(1193, 265, 640, 4000, 1000, 100), max_torque_nm=1.5),
}
for _n, _m in list(MODELS_BY_NUMBER.items()):
    # Model Number is read-only data: its default is the model's own number.
    _f = dict(_m.fields)
    _f["model_number"] = Field(0, 2, access="R", default=_n)
    MODELS_BY_NUMBER[_n] = Model(_m.name, _n, _f, _m.table_size, _m.fast_sync_read, _m.indirect_count, _m.max_torque_nm,
                                 _m.eeprom_end, _m.operating_modes)
MODELS_BY_NAME: dict[str, Model] = {m.name: m for m in MODELS_BY_NUMBER.values()}

HARDWARE_ERROR_BITS: dict[int, str] = {
    0: "input voltage",
    2: "overheating",
    3: "motor encoder",
    4: "electrical shock",
    5: "overload",
}

STATUS_ERRORS: dict[int, str] = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}



def register_model(model: Model) -> None:
    """Make a servo model known to the driver and the emulator by its number and name."""
    MODELS_BY_NUMBER[model.number] = model
    MODELS_BY_NAME[model.name] = model


def model_by_name(name: str) -> Model:
    try:
        return MODELS_BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown Dynamixel model {name!r}; known: {', '.join(sorted(MODELS_BY_NAME))}") from None


def decode_hardware_error(bits: int) -> list[str]:
    """Names of the set bits of Hardware Error Status (address 70)."""
    return [name for b, name in HARDWARE_ERROR_BITS.items() if bits & (1 << b)]


def hardware_error_bits(names: str | list[str]) -> int:
    """Inverse of `decode_hardware_error`; accepts "overload|overheat" or short names."""
    aliases = {"voltage": 0, "input-voltage": 0, "overheat": 2, "overheating": 2, "encoder": 3,
               "shock": 4, "electrical-shock": 4, "overload": 5}
    items = names.split("|") if isinstance(names, str) else names
    bits = 0
    for item in items:
        key = item.strip().lower().replace(" ", "-")
        if key not in aliases:
            raise ValueError(f"unknown hardware error {item!r}; known: {', '.join(sorted(aliases))}")
        bits |= 1 << aliases[key]
    return bits
