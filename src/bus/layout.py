"""Frame IDs, message names and value tables of the train network: the single source
the DBC generator, the codec users and the documentation agree on.

Nodes should build names with these helpers instead of formatting strings themselves,
so a renamed message breaks at import time, not on the bus.
"""

from __future__ import annotations

from decimal import Decimal
from enum import IntEnum

MIN_CARRIAGES = 2
#: Each per-carriage frame family owns a block of this many IDs, so any n up to it fits.
MAX_CARRIAGES = 64
DEFAULT_CARRIAGES = 6
#: 2: per-carriage ID blocks of 64 (state 0x140.., command 0x180..); 1 had blocks of 32.
PROTOCOL_VERSION = 2
#: Bit rate assumed for bus-load figures when none is given (a common train CAN rate).
DEFAULT_BITRATE = 500_000

#: Data ID = frame ID XOR this mask (stored in the DBC as attribute ``E2EDataID``).
E2E_DATA_ID_MASK = 0x5A00

PLANT_NODE = "PLANT"

#: Per-carriage families, one block of MAX_CARRIAGES IDs each, in priority order
#: (docs/interface.md says why: sensor before state before command).
CONTROL_ID = 0x010
SENSOR_BASE = 0x100
STATE_BASE = SENSOR_BASE + MAX_CARRIAGES  # 0x140
COMMAND_BASE = STATE_BASE + MAX_CARRIAGES  # 0x180
DIAG_BASE = 0x600
STATUS_BASE = 0x700
FAMILY_BASES = (SENSOR_BASE, STATE_BASE, COMMAND_BASE, DIAG_BASE, STATUS_BASE)

#: PLANT_Control.CyclePeriod is an unsigned 16-bit count of µs; below 100 µs no CAN
#: frame set of this train fits, so the DBC's range starts there.
CYCLE_PERIOD_US_MIN = 100
CYCLE_PERIOD_US_MAX = 65535
#: PLANT_Control and the ECUs' heartbeats during start-up (DBC GenMsgCycleTime).
ANNOUNCE_PERIOD_S = 0.1

CONTROL = "PLANT_Control"
RUN_INFO_ID = 0x011
RUN_INFO = "PLANT_RunInfo"


class RunState(IntEnum):
    """``PLANT_Control.RunState``: where the plant is in its run."""

    IDLE = 0
    STARTING = 1
    RUNNING = 2
    STOPPED = 3
    ABORTED = 4


class Mode(IntEnum):
    """``PLANT_Control.Mode``: lockstep waits for every command, realtime keeps the clock."""

    LOCKSTEP = 0
    REALTIME = 1


class CommandStatus(IntEnum):
    """``ECU_Command_k.Status``: the ECU's own verdict on the command it sends."""

    OK = 0
    DEGRADED = 1
    FAULT = 2


class DiagIndex(IntEnum):
    """``ECU_Diag_k.DiagIndex``: which controller term the multiplexed frame carries."""

    PHI_HAT = 0
    U_CONSENSUS = 1
    U_POTENTIAL = 2
    U_DISTURBANCE = 3


class NodeState(IntEnum):
    """``ECU_Status_k.NodeState``: heartbeat state, lets the plant see every ECU at start-up."""

    BOOT = 0
    READY = 1
    RUNNING = 2
    FAULT = 3


class InfoPage(IntEnum):
    """``PLANT_RunInfo.InfoPage``: which run parameter the multiplexed frame carries."""

    CURVE_V0 = 0
    CURVE_DECEL = 1
    BAND_LOW = 2
    BAND_HIGH = 3
    GAP = 4
    MASS = 5
    STIFFNESS = 6
    HARDENING = 7


#: (signal, unit, comment) of each ``InfoPage``; Index is 0, the coupler or the carriage.
INFO_SIGNALS: dict[InfoPage, tuple[str, str, str]] = {
    InfoPage.CURVE_V0: ("CurveV0", "m/s", "Desired braking curve: v* at t = 0."),
    InfoPage.CURVE_DECEL: ("CurveDecel", "m/s2", "Desired braking curve: deceleration a_r."),
    InfoPage.BAND_LOW: ("BandLow", "m", "Lower bound theta1 of the coupler deviation."),
    InfoPage.BAND_HIGH: ("BandHigh", "m", "Upper bound theta2 of the coupler deviation."),
    InfoPage.GAP: ("Gap", "m", "Nominal x_i - x_(i+1) of coupler Index."),
    InfoPage.MASS: ("Mass", "kg", "Mass of carriage Index."),
    InfoPage.STIFFNESS: ("Stiffness", "N/m", "Coupler Index stiffness kappa."),
    InfoPage.HARDENING: ("Hardening", "1/m2", "Coupler Index hardening epsilon."),
}


#: Multiplexed signal carried by each ``DiagIndex`` page.
DIAG_SIGNALS: dict[DiagIndex, str] = {
    DiagIndex.PHI_HAT: "PhiHat",
    DiagIndex.U_CONSENSUS: "UConsensus",
    DiagIndex.U_POTENTIAL: "UPotential",
    DiagIndex.U_DISTURBANCE: "UDisturbance",
}


def exact_value(raw: int, scale: float) -> float:
    """raw*scale rounded to the decimal the DBC shows, so min/max print as 52.4287, not ...04."""
    return float(Decimal(raw) * Decimal(repr(scale)))


#: Velocity and Position in sensor and state frames: signed fixed point of these widths
#: and scales (bus.dbcgen writes them into the DBC).
SPEED_BITS, SCALE_SPEED = 20, 1e-4
POSITION_BITS, SCALE_POSITION = 24, 1e-4
#: The largest |Velocity| a frame carries, m/s (52.4287 m/s, 188.7 km/h): a plant state
#: beyond it cannot be sent, so the runaway detector stops a run there
#: (hil.harness.runaway).
SPEED_MAX = exact_value((1 << (SPEED_BITS - 1)) - 1, SCALE_SPEED)

#: Width of the Cycle field: sensor/state frames carry cycle mod 128, command/diag mod 256.
SENSOR_CYCLE_BITS = 7
COMMAND_CYCLE_BITS = 8


def unwrap_cycle(field: int, bits: int, near: int) -> int:
    """The full cycle number whose low `bits` bits are `field`, closest to `near`."""
    span = 1 << bits
    delta = (field - near) % span
    if delta >= span // 2:
        delta -= span
    return near + delta


def cycle_period_us(dt: float) -> int:
    """PLANT_Control.CyclePeriod of a control period `dt` (s): what plant and ECUs compare."""
    return round(dt * 1e6)


def carriage_of(frame_id: int) -> int:
    """The carriage (1-based) a per-carriage frame ID belongs to; ValueError otherwise."""
    for base in FAMILY_BASES:
        if base <= frame_id < base + MAX_CARRIAGES:
            return frame_id - base + 1
    raise ValueError(f"frame ID {frame_id:#05x} belongs to no carriage")


def ecu_node(k: int) -> str:
    """Node name of carriage k's ECU (1-based)."""
    return f"ECU{k}"


def sensor(k: int) -> str:
    """Name of the plant's sensor frame for carriage k."""
    return f"PLANT_Sensor_{k}"


def state(k: int) -> str:
    """Name of ECU k's velocity/position broadcast to its neighbours."""
    return f"ECU_State_{k}"


def command(k: int) -> str:
    """Name of ECU k's brake force command to the plant."""
    return f"ECU_Command_{k}"


def diag(k: int) -> str:
    """Name of ECU k's multiplexed controller diagnostics."""
    return f"ECU_Diag_{k}"


def status(k: int) -> str:
    """Name of ECU k's heartbeat."""
    return f"ECU_Status_{k}"


def sensor_id(k: int) -> int:
    """Frame ID of ``PLANT_Sensor_k``."""
    return SENSOR_BASE + k - 1


def state_id(k: int) -> int:
    """Frame ID of ``ECU_State_k``."""
    return STATE_BASE + k - 1


def command_id(k: int) -> int:
    """Frame ID of ``ECU_Command_k``."""
    return COMMAND_BASE + k - 1


def diag_id(k: int) -> int:
    """Frame ID of ``ECU_Diag_k``."""
    return DIAG_BASE + k - 1


def status_id(k: int) -> int:
    """Frame ID of ``ECU_Status_k``."""
    return STATUS_BASE + k - 1


def e2e_data_id(frame_id: int) -> int:
    """Data ID the generator stores in the DBC; receivers read the attribute, not this."""
    return frame_id ^ E2E_DATA_ID_MASK


def frames_per_transmission(name: str, n: int) -> int:
    """Frames one transmission of a message takes: a page each for the multiplexed ones.

    ECU_Diag_k sends its 4 pages every cycle. PLANT_RunInfo sends 4 run-wide pages, a
    MASS page per carriage and GAP, STIFFNESS, HARDENING per coupler with every
    PLANT_Control (`plant.node.run_info_of`).
    """
    if name.startswith("ECU_Diag_"):
        return len(DIAG_SIGNALS)
    if name == RUN_INFO:
        return 4 + n + 3 * (n - 1)
    return 1


def tx_buffer_key(frame_id: int, data: bytes | bytearray) -> int:
    """The PDU a frame carries, for a controller with one transmit buffer per PDU (simcan's
    ``tx_buffers="per_id"``): 0, except for the multiplexed messages, whose pages are
    distinct PDUs sent together: ECU_Diag_k by DiagIndex (bits 12..15), PLANT_RunInfo by
    InfoPage (bits 12..15) and Index (bits 16..23), as `bus.dbcgen` lays them out. So a
    burst of pages is not collapsed into its last one, while the same page of a later
    cycle overwrites a stale one."""
    if len(data) < 3:
        return 0
    if frame_id == RUN_INFO_ID:
        return (data[1] >> 4) | (data[2] << 4)
    if DIAG_BASE <= frame_id < DIAG_BASE + MAX_CARRIAGES:
        return data[1] >> 4
    return 0
