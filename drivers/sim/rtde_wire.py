"""The RTDE wire format (protocol version 2) as UR controllers speak it on port 30004.

Only what a controller needs: framing, the variable type table, and packing of recipes.
Written from ur_rtde 1.6.5's ``src/rtde.cpp`` and ``robot_state.cpp`` (the client the fake
controller must satisfy), so every name the client may ask for has the type it expects.
All numbers are big-endian, as on the wire.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

HEADER = struct.Struct(">HB")  # total size (header included), command byte
PROTOCOL_VERSION = 2

# command bytes (ASCII letters)
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")

TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_VECTOR6D = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_qdd "
    "actual_current actual_current_as_torque actual_moment joint_control_output actual_TCP_pose "
    "actual_TCP_speed actual_TCP_force target_TCP_pose target_TCP_speed joint_temperatures "
    "actual_joint_voltage ft_raw_wrench payload_inertia tcp_offset"
).split()
_VECTOR3D = "actual_tool_accelerometer payload_cog elbow_position elbow_velocity".split()
_DOUBLE = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
    "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
    "standard_analog_input1 standard_analog_output0 standard_analog_output1 payload"
).split()
_UINT32 = "runtime_state robot_status_bits safety_status_bits output_bit_registers0_to_31 output_bit_registers32_to_63".split()
_UINT64 = "actual_digital_input_bits actual_digital_output_bits".split()
_INT32 = "robot_mode safety_mode".split()

OUTPUT_TYPES: dict[str, str] = {
    **{n: "VECTOR6D" for n in _VECTOR6D},
    **{n: "VECTOR3D" for n in _VECTOR3D},
    **{n: "DOUBLE" for n in _DOUBLE},
    **{n: "UINT32" for n in _UINT32},
    **{n: "UINT64" for n in _UINT64},
    **{n: "INT32" for n in _INT32},
    "joint_mode": "VECTOR6INT32",
    **{f"output_int_register_{i}": "INT32" for i in range(48)},
    **{f"output_double_register_{i}": "DOUBLE" for i in range(48)},
}

INPUT_TYPES: dict[str, str] = {
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D",
}


def frame(command: int, payload: bytes = b"") -> bytes:
    """One RTDE message: header plus payload."""
    return HEADER.pack(HEADER.size + len(payload), command) + payload


def split_messages(buffer: bytearray) -> list[tuple[int, bytes]]:
    """Take every complete message off the front of ``buffer`` (in place)."""
    out: list[tuple[int, bytes]] = []
    while len(buffer) >= HEADER.size:
        size, command = HEADER.unpack_from(buffer, 0)
        if size < HEADER.size:
            raise ValueError(f"RTDE message size {size} is smaller than its header")
        if len(buffer) < size:
            break
        out.append((command, bytes(buffer[HEADER.size : size])))
        del buffer[:size]
    return out


def parse_names(payload: bytes) -> list[str]:
    """ur_rtde sends names joined by commas with a trailing comma."""
    return [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]


@dataclass
class Recipe:
    """A set of variables with one struct layout; ``types`` may hold NOT_FOUND / IN_USE."""

    recipe_id: int
    names: list[str]
    types: list[str]
    frequency_hz: float = 0.0
    _struct: struct.Struct | None = field(default=None, repr=False)

    @property
    def valid(self) -> bool:
        return all(t in TYPE_FORMATS for t in self.types)

    @property
    def layout(self) -> struct.Struct:
        if self._struct is None:
            self._struct = struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in self.types))
        return self._struct

    def setup_reply(self) -> bytes:
        return struct.pack(">B", self.recipe_id) + ",".join(self.types).encode("ascii")

    def pack(self, values: dict[str, object]) -> bytes:
        """A data package: recipe id, then every variable in recipe order."""
        flat: list[object] = []
        for name, kind in zip(self.names, self.types):
            v = values[name]
            if kind.startswith("VECTOR"):
                flat.extend(v)  # type: ignore[arg-type]
            else:
                flat.append(v)
        return struct.pack(">B", self.recipe_id) + self.layout.pack(*flat)

    def unpack(self, body: bytes) -> dict[str, object]:
        """Decode a client's data package body (after the recipe id byte).

        ur_rtde sometimes sends fewer bytes than the recipe holds (a command that uses only
        the first registers), so only the complete leading fields are decoded.
        """
        out: dict[str, object] = {}
        offset = 0
        for name, kind in zip(self.names, self.types):
            fmt = ">" + TYPE_FORMATS[kind]
            size = struct.calcsize(fmt)
            if offset + size > len(body):
                break
            vals = struct.unpack_from(fmt, body, offset)
            out[name] = list(vals) if kind.startswith("VECTOR") else vals[0]
            offset += size
        return out


def output_recipe(recipe_id: int, names: list[str], frequency_hz: float) -> Recipe:
    return Recipe(recipe_id, names, [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names], frequency_hz)


def input_recipe(recipe_id: int, names: list[str], in_use: set[str] | None = None) -> Recipe:
    in_use = in_use or set()
    types = ["IN_USE" if n in in_use else INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
    return Recipe(recipe_id, names, types)
