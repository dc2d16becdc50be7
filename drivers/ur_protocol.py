"""The UR controller's network protocol as ur_rtde speaks it: ports, status bits, the control
script's register handshake. Shared by the UR5e driver (drivers/ur5e.py) and the fake
controller that stands in for the arm (drivers/sim/fake_ur.py), so both read one table.

Sources: Universal Robots' RTDE guide (ports, ``safety_status_bits``) and ur_rtde's
``rtde_control_interface.h`` (the script's ready/done and runtime-state codes, the commands
it runs in real time).
"""

from __future__ import annotations

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003  # the secondary client interface: URScript programs

# safety_status_bits: bit indices
SAFETY_BIT_NORMAL = 0
SAFETY_BIT_PROTECTIVE = 2
SAFETY_BITS_EMERGENCY = (5, 6, 7)  # robot, system and safeguard emergency stop

# ur_rtde's control script constants (rtde_control_interface.h)
RDY_FOR_CMD = 1
DONE_WITH_CMD = 2
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
REALTIME_CMDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
