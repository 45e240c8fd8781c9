"""Generate the train's DBC for n carriages, and load it back strictly.

The database is built from cantools objects and written by cantools' own DBC writer, so
the text is always something cantools (and, through it, Vector-style tools) accepts; the
only post-processing is CRLF -> LF so the committed file diffs cleanly in git.

Regenerate the committed file with ``python -m bus.dbcgen --carriages 6 -o dbc/train.dbc``.

Besides the frames it carries the attributes other tools look for to simulate a node
from the DBC alone (Vector's interaction layer, canmatrix, cantools): ``BusType``,
``Baudrate``, ``VFrameFormat`` per message and ``GenSigStartValue`` per signal (see
``START_VALUES``), next to the E2E attributes.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections import OrderedDict
from collections.abc import Sequence
from enum import IntEnum
from pathlib import Path

import cantools
from cantools.database.can import Bus, Database, Message, Node, Signal
from cantools.database.can.formats.dbc import DbcSpecifics
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.conversion import BaseConversion
from cantools.typechecking import Choices

from bus import layout
from bus.errors import DbcError
from bus.layout import (
    ANNOUNCE_PERIOD_S,
    CYCLE_PERIOD_US_MAX,
    CYCLE_PERIOD_US_MIN,
    DEFAULT_BITRATE,
    DIAG_SIGNALS,
    INFO_SIGNALS,
    MAX_CARRIAGES,
    MIN_CARRIAGES,
    PLANT_NODE,
    PROTOCOL_VERSION,
    CommandStatus,
    DiagIndex,
    InfoPage,
    Mode,
    NodeState,
    RunState,
)

#: Vector interaction-layer send types (index = value stored in the DBC).
SEND_TYPES = ["Cyclic", "Spontaneous", "CyclicIfActive", "CyclicAndSpontaneous", "NoMsgSendType"]

CONTROL_CYCLE_MS = round(ANNOUNCE_PERIOD_S * 1000)
STATUS_CYCLE_MS = CONTROL_CYCLE_MS
FLOAT_LIMIT = 1e9

_DEF_CYCLE = DbcAttributeDefinition(
    "GenMsgCycleTime", default_value=0, kind="BO_", type_name="INT", minimum=0, maximum=65535
)
_DEF_SEND = DbcAttributeDefinition(
    "GenMsgSendType", default_value="Cyclic", kind="BO_", type_name="ENUM", choices=SEND_TYPES
)
_DEF_DATA_ID = DbcAttributeDefinition(
    "E2EDataID", default_value=0, kind="BO_", type_name="INT", minimum=0, maximum=65535
)
#: The E2E configuration every message uses (docs/interface.md); bus.codec checks them.
_DEF_E2E_PROFILE = DbcAttributeDefinition("E2EProfile", default_value="", type_name="STRING")
_DEF_E2E_MODE = DbcAttributeDefinition("E2EDataIDMode", default_value="", type_name="STRING")
_DEF_BUS_TYPE = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
_DEF_DB_NAME = DbcAttributeDefinition("DBName", default_value="", type_name="STRING")
_DEF_PROTOCOL = DbcAttributeDefinition(
    "ProtocolVersion", default_value=0, type_name="INT", minimum=0, maximum=255
)

# -- standard attributes other tools look for (Vector interaction layer, canmatrix) -------
#: Classic CAN's nominal bit rate, bit/s; `Baudrate` is what CANoe and cantools read.
#: (`BaudrateCANFD` and BusType "CAN FD" belong to FD layouts; this train has none.)
BAUDRATE_MAX = 1_000_000
_DEF_BAUDRATE = DbcAttributeDefinition(
    "Baudrate", default_value=DEFAULT_BITRATE, type_name="INT", minimum=1, maximum=BAUDRATE_MAX
)
#: Vector's frame formats, index = the value stored in the DBC (the gaps are reserved).
FRAME_FORMATS = ["StandardCAN", "ExtendedCAN", "reserved", "J1939PG", *["reserved"] * 10,
                 "StandardCAN_FD", "ExtendedCAN_FD"]
_DEF_FRAME_FORMAT = DbcAttributeDefinition(
    "VFrameFormat", default_value="StandardCAN", kind="BO_", type_name="ENUM",
    choices=FRAME_FORMATS,
)
#: Raw value a signal has before its node's application first sets it: what an
#: interaction layer sends from the DBC alone. 0 (IDLE, LOCKSTEP, OK, BOOT, no force, no
#: page) unless a field has no 0: the train's own size, cycle and carriage, the protocol.
#: A frame of start values carries CRC 0, which fails the E2E check for every message
#: but ECU_State_44 (trains of 44 or more): receivers reject such frames (docs/interface.md).
START_VALUES = {"Carriages": "n", "CyclePeriod": "cycle_us", "Carriage": "k",
                "ProtocolVersion": "protocol"}
_DEF_START_VALUE = DbcAttributeDefinition(
    "GenSigStartValue", default_value=0, kind="SG_", type_name="FLOAT", minimum=-FLOAT_LIMIT,
    maximum=FLOAT_LIMIT,
)
STANDARD_DEFINITIONS = (_DEF_BAUDRATE, _DEF_FRAME_FORMAT, _DEF_START_VALUE)


def _standard_attributes(messages: list[Message], n: int, cycle_ms: int) -> None:
    """VFrameFormat on every message, GenSigStartValue on every signal (START_VALUES)."""
    known = {"n": n, "cycle_us": min(cycle_ms * 1000, CYCLE_PERIOD_US_MAX),
             "protocol": PROTOCOL_VERSION}
    for message in messages:
        frame_format = ("Extended" if message.is_extended_frame else "Standard") + (
            "CAN_FD" if message.is_fd else "CAN")
        assert message.dbc is not None  # every message is built with DbcSpecifics
        attribute: DbcAttribute = DbcAttribute(FRAME_FORMATS.index(frame_format),
                                               _DEF_FRAME_FORMAT)
        message.dbc.attributes["VFrameFormat"] = attribute
        for signal in message.signals:
            what = START_VALUES.get(signal.name)
            if what == "k":
                signal.raw_initial = layout.carriage_of(message.frame_id)
            else:
                signal.raw_initial = 0 if what is None else known[what]


def _choices(enum: type[IntEnum]) -> Choices:
    return OrderedDict((int(member), member.name) for member in enum)


def _uint(
    name: str, start: int, length: int, receivers: list[str], comment: str, *,
    minimum: int = 0, maximum: int | None = None, unit: str = "",
    choices: type[IntEnum] | None = None, is_multiplexer: bool = False,
) -> Signal:
    """Unsigned integer signal, scale 1; the range defaults to the full raw range."""
    if maximum is None:
        maximum = max(choices) if choices is not None else (1 << length) - 1
    conversion = BaseConversion.factory(
        scale=1, offset=0, choices=_choices(choices) if choices is not None else None
    )
    return Signal(
        name, start, length, "little_endian", is_signed=False, conversion=conversion,
        minimum=minimum, maximum=maximum, unit=unit, comment=comment, receivers=receivers,
        is_multiplexer=is_multiplexer,
    )


def _scaled(
    name: str, start: int, length: int, scale: float, unit: str, receivers: list[str],
    comment: str,
) -> Signal:
    """Signed fixed-point signal whose min/max span the full raw range."""
    half = 1 << (length - 1)
    return Signal(
        name, start, length, "little_endian", is_signed=True,
        conversion=BaseConversion.factory(scale=scale, offset=0),
        minimum=layout.exact_value(-half, scale),
        maximum=layout.exact_value(half - 1, scale), unit=unit,
        comment=comment, receivers=receivers,
    )


def _float32(
    name: str, receivers: list[str], comment: str, mux: int | None = None, *,
    unit: str = "N", mux_signal: str = "DiagIndex",
) -> Signal:
    """IEEE-754 single at bits 32..63 (SIG_VALTYPE_ 1), bounded to +-1e9."""
    return Signal(
        name, 32, 32, "little_endian", is_signed=True,
        conversion=BaseConversion.factory(scale=1, offset=0, is_float=True),
        minimum=-FLOAT_LIMIT, maximum=FLOAT_LIMIT, unit=unit, comment=comment,
        receivers=receivers, multiplexer_ids=None if mux is None else [mux],
        multiplexer_signal=None if mux is None else mux_signal,
    )


def _e2e_signals(receivers: list[str]) -> list[Signal]:
    """CRC and alive counter every frame carries (AUTOSAR E2E Profile 1 placement)."""
    return [
        _uint("CRC", 0, 8, receivers,
              "AUTOSAR E2E Profile 1 (1A) CRC: poly 0x1D, start 0x00, no final XOR, over "
              "E2EDataID low byte, high byte, then bytes 1..7."),
        _uint("Counter", 8, 4, receivers, "E2E alive counter, 0..14, +1 per transmission.",
              maximum=14),
    ]


def _kinematics(receivers: list[str], source: str) -> list[Signal]:
    """Cycle/velocity/position layout shared by the sensor and state frames."""
    return [
        _uint("Cycle", 12, 7, receivers, "Cycle number modulo 128 the values belong to."),
        _uint("AdhesionLimited", 19, 1, receivers,
              "1: the brake force of the last period fell short of the demand (WSP acting)."),
        _scaled("Velocity", 20, layout.SPEED_BITS, layout.SCALE_SPEED, "m/s", receivers,
                f"Velocity of {source}, positive forward."),
        _scaled("Position", 40, layout.POSITION_BITS, layout.SCALE_POSITION, "m",
                receivers,
                f"Position of {source} from the run's origin, positive forward."),
    ]


def _message(
    frame_id: int, name: str, sender: str, signals: list[Signal], comment: str,
    cycle_ms: int, send_type: str,
) -> Message:
    attributes: OrderedDict[str, DbcAttribute] = OrderedDict()
    attributes["GenMsgSendType"] = DbcAttribute(SEND_TYPES.index(send_type), _DEF_SEND)
    attributes["E2EDataID"] = DbcAttribute(layout.e2e_data_id(frame_id), _DEF_DATA_ID)
    return Message(
        frame_id=frame_id, name=name, length=8, signals=signals, comment=comment,
        senders=[sender], send_type=send_type, cycle_time=cycle_ms,
        dbc_specifics=DbcSpecifics(attributes=attributes), strict=True,
    )


def build_database(n: int, cycle_ms: int = 1, bitrate: int = DEFAULT_BITRATE) -> Database:
    """The train database as cantools objects (what ``generate_dbc`` writes)."""
    if not isinstance(n, int) or not MIN_CARRIAGES <= n <= MAX_CARRIAGES:
        raise DbcError(f"carriages must be an int in {MIN_CARRIAGES}..{MAX_CARRIAGES}, got {n!r}")
    if not isinstance(cycle_ms, int) or not 1 <= cycle_ms <= 65535:
        raise DbcError(f"cycle_ms must be an int in 1..65535, got {cycle_ms!r}")
    if not isinstance(bitrate, int) or not 1 <= bitrate <= BAUDRATE_MAX:
        raise DbcError(f"bitrate must be an int in 1..{BAUDRATE_MAX} bit/s (classic CAN), "
                       f"got {bitrate!r}")
    ecus = [layout.ecu_node(k) for k in range(1, n + 1)]
    plant = [PLANT_NODE]
    messages = [
        _message(
            layout.CONTROL_ID, layout.CONTROL, PLANT_NODE,
            [
                *_e2e_signals(ecus),
                _uint("RunState", 12, 4, ecus, "Plant run state.", choices=RunState),
                _uint("Carriages", 16, 8, ecus, "Number of carriages in this run.",
                      minimum=1, maximum=MAX_CARRIAGES),
                _uint("CyclePeriod", 24, 16, ecus, "Control period of the run.",
                      minimum=CYCLE_PERIOD_US_MIN, maximum=CYCLE_PERIOD_US_MAX, unit="us"),
                _uint("Mode", 40, 2, ecus, "Scheduling mode of the run.", choices=Mode),
                _uint("Cycle", 48, 16, ecus,
                      "Cycle number the next sensor frames will carry (full 16 bits)."),
            ],
            "Run control: broadcast every 100 ms during start-up and on every state change.",
            CONTROL_CYCLE_MS, "CyclicAndSpontaneous",
        )
    ]
    messages.append(_message(
        layout.RUN_INFO_ID, layout.RUN_INFO, PLANT_NODE,
        [
            *_e2e_signals(ecus),
            _uint("InfoPage", 12, 4, ecus, "Multiplexer: which run parameter this frame holds.",
                  choices=InfoPage, is_multiplexer=True),
            _uint("Index", 16, 8, ecus,
                  "Carriage or coupler (1-based) the value belongs to; 0 for run-wide values."),
            *(
                _float32(signal, ecus, comment, mux=int(page), unit=unit,
                         mux_signal="InfoPage")
                for page, (signal, unit, comment) in INFO_SIGNALS.items()
            ),
        ],
        "Plant -> all: the run's parameters, sent with every PLANT_Control, so that a "
        "capture describes its own run (desired curve, coupler band, gaps, masses, couplers).",
        CONTROL_CYCLE_MS, "CyclicAndSpontaneous",
    ))
    for k in range(1, n + 1):
        me = [layout.ecu_node(k)]
        others = [e for e in ecus if e != me[0]] + plant
        messages.append(_message(
            layout.sensor_id(k), layout.sensor(k), PLANT_NODE,
            [*_e2e_signals(me), *_kinematics(me, f"carriage {k} as measured by the plant")],
            f"Plant -> ECU{k}: measured state of carriage {k}; starts the cycle like a SYNC.",
            cycle_ms, "Cyclic",
        ))
        messages.append(_message(
            layout.state_id(k), layout.state(k), me[0],
            [*_e2e_signals(others), *_kinematics(others, f"carriage {k} as shared by ECU{k}")],
            f"ECU{k} -> neighbours: velocity/displacement data interaction of carriage {k}.",
            cycle_ms, "Cyclic",
        ))
        messages.append(_message(
            layout.command_id(k), layout.command(k), me[0],
            [
                *_e2e_signals(plant),
                _uint("Status", 12, 4, plant, "ECU verdict on this command.",
                      choices=CommandStatus),
                _uint("Cycle", 16, 8, plant, "Cycle number modulo 256 this command answers."),
                _float32("BrakeForce", plant,
                         f"Brake force demanded on carriage {k}; positive = retarding."),
            ],
            f"ECU{k} -> plant: brake force command of carriage {k}.",
            cycle_ms, "Cyclic",
        ))
        messages.append(_message(
            layout.diag_id(k), layout.diag(k), me[0],
            [
                *_e2e_signals(plant),
                _uint("DiagIndex", 12, 4, plant, "Multiplexer: controller term carried.",
                      choices=DiagIndex, is_multiplexer=True),
                _uint("Cycle", 16, 8, plant, "Cycle number modulo 256 of the term."),
                *(
                    _float32(signal, plant, f"Controller term {index.name} of ECU{k}.",
                             mux=int(index))
                    for index, signal in DIAG_SIGNALS.items()
                ),
            ],
            f"ECU{k} -> plant: controller internals, one multiplexed page per term.",
            cycle_ms, "Cyclic",
        ))
        messages.append(_message(
            layout.status_id(k), layout.status(k), me[0],
            [
                *_e2e_signals(plant),
                _uint("NodeState", 12, 4, plant, "Heartbeat state of the ECU.",
                      choices=NodeState),
                _uint("Carriage", 16, 8, plant, "Carriage index this ECU controls.",
                      minimum=1, maximum=MAX_CARRIAGES),
                _uint("ProtocolVersion", 24, 8, plant, "Bus protocol version the ECU speaks."),
            ],
            f"ECU{k} -> plant: READY every 100 ms from the plant's STARTING until RUNNING "
            "(the plant starts when every ECU is READY), then once on each state change.",
            STATUS_CYCLE_MS, "CyclicIfActive",
        ))
    messages.sort(key=lambda message: message.frame_id)
    _standard_attributes(messages, n, cycle_ms)
    nodes = [Node(PLANT_NODE, comment="Train dynamics plant (HIL simulator).")]
    nodes += [Node(e, comment=f"Brake ECU of carriage {k}.") for k, e in enumerate(ecus, 1)]
    definitions: OrderedDict[str, DbcAttributeDefinition] = OrderedDict(
        (d.name, d)
        for d in (_DEF_BUS_TYPE, _DEF_DB_NAME, _DEF_PROTOCOL, _DEF_E2E_PROFILE, _DEF_E2E_MODE,
                  _DEF_CYCLE, _DEF_SEND, _DEF_DATA_ID, *STANDARD_DEFINITIONS)
    )
    attributes: OrderedDict[str, DbcAttribute] = OrderedDict(
        [
            ("BusType", DbcAttribute("CAN", _DEF_BUS_TYPE)),
            ("DBName", DbcAttribute("railbrake", _DEF_DB_NAME)),
            ("ProtocolVersion", DbcAttribute(PROTOCOL_VERSION, _DEF_PROTOCOL)),
            ("E2EProfile", DbcAttribute("PROFILE_01", _DEF_E2E_PROFILE)),
            ("E2EDataIDMode", DbcAttribute("BOTH", _DEF_E2E_MODE)),
        ]
    )
    return Database(
        messages=messages, nodes=nodes,
        buses=[Bus("railbrake", baudrate=bitrate)],  # cantools writes it as Baudrate
        version=f"railbrake-hil protocol {PROTOCOL_VERSION}, {n} carriages",
        dbc_specifics=DbcSpecifics(attributes=attributes, attribute_definitions=definitions),
        strict=True,
    )


_DEF_SECOC = DbcAttributeDefinition("SecOCProfile", default_value="", type_name="STRING")


def secured_database(n: int, cycle_ms: int = 1, bitrate: int = DEFAULT_BITRATE) -> Database:
    """The train database with authenticated frames (bus.secoc): every message a 16-byte
    CAN FD frame, the E2E layout in bytes 0..7, then SecOC_Freshness (the low 16 bits of
    the sender's freshness value) and SecOC_MAC (48 bits of AES-128-CMAC)."""
    from bus.secoc import AUTHENTIC_LENGTH, FRESHNESS_BYTES, MAC_BYTES, SECURED_LENGTH

    db = build_database(n, cycle_ms, bitrate)
    fv_start = 8 * AUTHENTIC_LENGTH
    mac_start = fv_start + 8 * FRESHNESS_BYTES
    messages = []
    for m in db.messages:
        receivers = sorted({r for s in m.signals for r in s.receivers})
        signals = [*m.signals,
                   _uint("SecOC_Freshness", fv_start, 8 * FRESHNESS_BYTES, receivers,
                         "SecOC: low 16 bits of the sender's freshness value for this ID."),
                   _uint("SecOC_MAC", mac_start, 8 * MAC_BYTES, receivers,
                         "SecOC: first 48 bits of AES-128-CMAC(sender key, DataID BE || "
                         "bytes 0..7 || full freshness 64-bit BE).")]
        attributes = OrderedDict(m.dbc.attributes if m.dbc is not None else {})
        frame_format: DbcAttribute = DbcAttribute(FRAME_FORMATS.index("StandardCAN_FD"),
                                                   _DEF_FRAME_FORMAT)
        attributes["VFrameFormat"] = frame_format
        messages.append(Message(
            frame_id=m.frame_id, name=m.name, length=SECURED_LENGTH, signals=signals,
            comment=m.comment, senders=m.senders, send_type=m.send_type,
            cycle_time=m.cycle_time, is_fd=True,
            dbc_specifics=DbcSpecifics(attributes=attributes), strict=True))
    assert db.dbc is not None
    definitions = OrderedDict(db.dbc.attribute_definitions)
    definitions["SecOCProfile"] = _DEF_SECOC
    attributes = OrderedDict(db.dbc.attributes)
    attributes["BusType"] = DbcAttribute("CAN FD", _DEF_BUS_TYPE)
    attributes["SecOCProfile"] = DbcAttribute("CMAC-AES128-48bit-MAC-16bit-FV", _DEF_SECOC)
    return Database(messages=messages, nodes=db.nodes, version=f"{db.version}, SecOC",
                    dbc_specifics=DbcSpecifics(attributes=attributes,
                                               attribute_definitions=definitions),
                    strict=True)


@functools.lru_cache(maxsize=32)
def generate_dbc(n: int, cycle_ms: int = 1, bitrate: int = DEFAULT_BITRATE, *,
                 secured: bool = False) -> str:
    """Deterministic DBC text for n carriages (2..64) with control period ``cycle_ms``;
    `secured`: the authenticated CAN FD layouts (`secured_database`). Made once per
    arguments and process (cantools' writer takes about 1 s at n = 64)."""
    db = (secured_database(n, cycle_ms, bitrate) if secured
          else build_database(n, cycle_ms, bitrate))
    return db.as_dbc_string().replace("\r\n", "\n")


def carriages_of(db: Database) -> int:
    """Number of carriages a train database describes (count of sensor frames)."""
    return sum(1 for m in db.messages if m.name.startswith("PLANT_Sensor_"))


def load_database(n: int | None = None, path: str | Path | None = None) -> Database:
    """Load the DBC at ``path`` strictly, or generate one for n carriages (default 6).

    Given both, the file must describe exactly n carriages: a stale committed DBC then
    fails here instead of as a missing frame at run time.
    """
    if path is None:
        text = generate_dbc(layout.DEFAULT_CARRIAGES if n is None else n)
        generated = cantools.database.load_string(text, database_format="dbc", strict=True)
        assert isinstance(generated, Database)  # a DBC string always loads as a CAN database
        return generated
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as error:  # cantools raises ParseError, Error, OSError, UnicodeError...
        raise DbcError(f"cannot load DBC file {str(path)!r}: {error}") from error
    if not isinstance(db, Database):
        raise DbcError(f"DBC file {str(path)!r} is not a CAN database")
    if n is not None and carriages_of(db) != n:
        raise DbcError(f"DBC file {str(path)!r} describes {carriages_of(db)} carriages, not {n}")
    return db


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: write the DBC for ``--carriages`` to ``-o`` (stdout by default)."""
    parser = argparse.ArgumentParser(prog="python -m bus.dbcgen", description=__doc__)
    parser.add_argument("--carriages", "-n", type=int, default=layout.DEFAULT_CARRIAGES)
    parser.add_argument("--cycle-ms", type=int, default=1, help="control period in ms")
    parser.add_argument("-b", "--bitrate", type=int, default=DEFAULT_BITRATE,
                        help="the bus's bit rate, the DBC's Baudrate (default %(default)s)")
    parser.add_argument("-o", "--output", type=Path, help="output file (default: stdout)")
    parser.add_argument("--secoc", action="store_true",
                        help="authenticated frames: 16-byte CAN FD layouts with freshness "
                             "and MAC (bus.secoc)")
    args = parser.parse_args(argv)
    try:
        text = generate_dbc(args.carriages, args.cycle_ms, args.bitrate, secured=args.secoc)
    except DbcError as error:
        parser.error(str(error))
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text, encoding="ascii", newline="\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
