"""Faults as data: the `[[fault]]` entries of a scenario and `hil run --fault`.

A fault names what to do (`kind`), to what (`target`: a message of the train's DBC, a
node, or for babbling a frame ID), when (`start`, `duration`; s of simulated time) and
with which `seed`; each kind has a few options of its own (`KINDS`). This module only
describes and checks them; `hil.faults` injects them into a run. Every key is checked
like the rest of a scenario (`hil.scenario.loader`, the `FAULT_LIMITS` ranges) and a bad
one is a `ScenarioError` naming the file or option, the key and the reason.

The same entry on the command line: ``--fault KIND:TARGET[,key=value...]``, e.g.
``--fault drop:ECU_State_3,start=1.0,duration=0.05``.
"""

from __future__ import annotations

import difflib
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from bus import layout

REQUIRED = object()  # an option without a default

#: kind -> {option: (type, default, help)}; types: "int", "float", "bool", "str".
KINDS: dict[str, dict[str, tuple[str, Any, str]]] = {
    "drop": {"every": ("int", 1, "drop every N-th frame of the window (1: all)"),
             "count": ("int", 0, "at most this many frames (0: no limit)")},
    "delay": {"delay": ("float", REQUIRED, "s each frame is held back (required)"),
              "count": ("int", 0, "at most this many frames (0: no limit)")},
    "corrupt": {"bit": ("int", -1, "payload bit to flip, 0..63 (-1: drawn from the seed, "
                                   "outside the CRC byte)"),
                "repair_crc": ("bool", False, "recompute the E2E CRC after the flip (a "
                                              "faulty gateway): only plausibility can see it"),
                "every": ("int", 1, "every N-th frame of the window"),
                "count": ("int", 0, "at most this many frames (0: no limit)")},
    "repeat": {"copies": ("int", 1, "extra copies of each frame, 1..14"),
               "every": ("int", 1, "every N-th frame of the window"),
               "count": ("int", 0, "at most this many frames (0: no limit)")},
    "resequence": {"age": ("int", 5, "replay the frame sent this many frames earlier, 1..63"),
                   "count": ("int", 1, "replays (one per cycle from start)")},
    "insert": {"count": ("int", 1, "inserted frames (one per cycle from start)")},
    "masquerade": {"signal": ("str", "", "the signal to forge (default: the message's "
                                         "payload: BrakeForce, RunState ABORTED, Position)"),
                   "value": ("float", None, "its forged value (default: per message)"),
                   "count": ("int", 0, "forged frames, one per cycle (0: the whole window)")},
    "babble": {"rate": ("float", REQUIRED, "frames per second (required)"),
               "valid": ("bool", False, "random payloads (false) or the ID's own layout "
                                        "with a correct CRC and counter (true)")},
    "crash": {},
    "hang": {},
    "restart": {},
    "plant_silence": {},
    "bit_errors": {"count": ("int", 1, "transmission attempts destroyed"),
                   "id": ("int", -1, "only frames of this ID (-1: any of the node's)")},
    "bus_off": {},
}
#: Kinds whose target is a message (and which act on its frames).
FRAME_KINDS = frozenset({"drop", "delay", "corrupt", "repeat", "resequence", "insert",
                         "masquerade"})
NODE_KINDS = frozenset({"crash", "hang", "restart"})
#: Kinds that need a bus with bit time (simcan with a bitrate).
TIMED_KINDS = frozenset({"bit_errors", "bus_off"})

#: Ranges of the numeric keys, merged into the loader's LIMITS (same style).
FAULT_LIMITS: dict[str, tuple[float, float, str]] = {
    "fault.start": (0.0, 3600.0, "s of simulated time"),
    "fault.duration": (1e-6, 3600.0, "s"),
    "fault.delay": (1e-6, 1.0, "s; longer is a lost frame"),
    "fault.rate": (1.0, 1e6, "frames per second (1 Mbit/s carries at most ~8 900)"),
    "fault.value": (-1e9, 1e9, "the DBC's float range"),
}
_INT_RANGES = {"every": (1, 1_000_000), "count": (0, 1_000_000), "copies": (1, 14),
               "age": (1, 63), "bit": (-1, 63), "id": (-1, 0x7FF),
               "seed": (0, 2**32 - 1)}


class TableReader(Protocol):
    """What `hil.scenario.loader._Reader` offers (so this module does not import it)."""

    table: dict[str, Any]

    def fail(self, name: str, reason: str) -> Exception: ...

    def raw(self, name: str, default: Any = ...) -> Any: ...

    def number(self, name: str, default: Any = ..., *, positive: bool = False,
               nonneg: bool = False) -> float: ...

    def integer(self, name: str, default: Any = ..., *, lo: int | None = None,
                hi: int | None = None) -> int: ...

    def string(self, name: str, default: Any = ...) -> str: ...

    def boolean(self, name: str, default: Any = ...) -> bool: ...

    def finish(self) -> None: ...


@dataclass(frozen=True)
class FaultSpec:
    """One fault to inject: what, to what, when (s), with which seed and options."""

    kind: str
    target: str
    start: float
    duration: float | None = None  # None: to the end of the run
    seed: int = 0
    options: tuple[tuple[str, Any], ...] = field(default=())

    def option(self, name: str) -> Any:
        """An option's value (its default if the entry did not give it)."""
        for key, value in self.options:
            if key == name:
                return value
        return KINDS[self.kind][name][1]

    @property
    def end(self) -> float | None:
        return None if self.duration is None else self.start + self.duration

    def label(self) -> str:
        """Short text for tables and logs."""
        window = (f"from {self.start:g} s" if self.duration is None
                  else f"{self.start:g}..{self.start + self.duration:g} s")
        extra = "".join(f", {k}={v}" for k, v in self.options)
        return f"{self.kind} {self.target} {window}{extra}"

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "target": self.target, "start": self.start,
                "duration": self.duration, "seed": self.seed, **dict(self.options)}


def message_names(n: int) -> list[str]:
    """Every message of the n-carriage train's DBC."""
    names = [layout.CONTROL, layout.RUN_INFO]
    for k in range(1, n + 1):
        names += [layout.sensor(k), layout.state(k), layout.command(k), layout.diag(k),
                  layout.status(k)]
    return names


def _close(name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _target(r: TableReader, kind: str, n: int) -> str:
    raw = r.raw("target")
    if kind == "babble" and isinstance(raw, int) and not isinstance(raw, bool):
        if not 0 <= raw <= 0x7FF:
            raise r.fail("target", f"frame ID {raw} is not an 11-bit ID (0..0x7FF)")
        return f"{raw:#05x}"
    if not isinstance(raw, str):
        raise r.fail("target", f"expected a string, got {type(raw).__name__} {raw!r}")
    nodes = [layout.ecu_node(k) for k in range(1, n + 1)]
    messages = message_names(n)
    if kind in FRAME_KINDS:
        if raw not in messages:
            raise r.fail("target", f"{raw!r} is no message of the {n}-carriage train"
                                   + _close(raw, messages))
    elif kind in NODE_KINDS:
        if raw not in nodes:
            raise r.fail("target", f"{raw!r}: a {kind} needs an ECU, ECU1..ECU{n}"
                                   + _close(raw, nodes))
    elif kind == "plant_silence":
        if raw != layout.PLANT_NODE:
            raise r.fail("target", f"{raw!r}: plant_silence targets PLANT")
    elif kind in TIMED_KINDS:
        if raw not in [*nodes, layout.PLANT_NODE]:
            raise r.fail("target", f"{raw!r}: {kind} needs a node, PLANT or ECU1..ECU{n}"
                                   + _close(raw, nodes))
    elif kind == "babble":
        if re.fullmatch(r"0x[0-9a-fA-F]{1,3}", raw):
            value = int(raw, 16)
            if value > 0x7FF:
                raise r.fail("target", f"frame ID {raw} is not an 11-bit ID (0..0x7FF)")
            return f"{value:#05x}"
        if raw not in messages:
            raise r.fail("target", f"{raw!r}: babble needs a message name or a frame ID "
                                   "such as 0x000" + _close(raw, messages))
    return raw


def parse_fault(r: TableReader, n: int, end: float) -> FaultSpec:
    """One `[[fault]]` table (or `--fault` option) of an n-carriage run that ends at `end`."""
    kind = r.string("kind")
    if kind not in KINDS:
        raise r.fail("kind", f"unknown fault {kind!r}{_close(kind, list(KINDS))} (known: "
                             + ", ".join(KINDS) + ")")
    target = _target(r, kind, n)
    start = r.number("start", nonneg=True)
    if start >= end:
        raise r.fail("start", f"{start:g} s is not before the run's end ({end:g} s)")
    duration = None if r.raw("duration", None) is None else r.number("duration",
                                                                      positive=True)
    seed = r.integer("seed", 0, lo=0, hi=_INT_RANGES["seed"][1])
    options: list[tuple[str, Any]] = []
    for name, (typ, default, _) in KINDS[kind].items():
        if name not in r.table:
            if default is REQUIRED:
                raise r.fail(name, f"missing: a {kind} needs it")
            r.raw(name, default)  # mark it known
            continue
        value: Any
        if typ == "int":
            lo, hi = _INT_RANGES[name]
            value = r.integer(name, lo=lo, hi=hi)
        elif typ == "float":
            value = r.number(name, positive=name in ("delay", "rate"))
        elif typ == "bool":
            value = r.boolean(name)
        else:
            value = r.string(name)
        options.append((name, value))
    spec = FaultSpec(kind, target, start, duration, seed, tuple(options))
    if kind == "masquerade":
        _check_masquerade(r, spec, n)
    if kind == "corrupt" and spec.option("repair_crc") and 0 <= spec.option("bit") < 8:
        raise r.fail("bit", f"bit {spec.option('bit')} is in the E2E CRC byte (bits 0..7), "
                            "which repair_crc recomputes: the frame would not change; "
                            "pick a bit of 8..63")
    if kind == "babble" and spec.option("valid") and spec.target.startswith("0x"):
        raise r.fail("valid", f"{spec.target} is a bare frame ID: a valid babble needs a "
                              "message of the DBC as target (its layout, CRC and counter)")
    if kind == "bit_errors" and spec.option("count") < 1:
        raise r.fail("count", "must be at least 1")
    r.finish()
    return spec


#: The signal a masquerade forges by default, and its value, per message family.
MASQUERADE_DEFAULTS: dict[str, tuple[str, float]] = {
    "ECU_Command": ("BrakeForce", -200_000.0),  # 200 kN of traction on a braking train
    "PLANT_Control": ("RunState", float(layout.RunState.ABORTED)),
    # Position and Velocity are offsets to the real value (hil.faults.inject): a forged
    # state that stays plausible (ecu.node's check), 2 mm off, or 0.5 m/s too fast
    "ECU_State": ("Position", 0.002),
    "PLANT_Sensor": ("Velocity", 0.5),
    "ECU_Status": ("NodeState", float(layout.NodeState.FAULT)),
}


def masquerade_target(spec: FaultSpec) -> tuple[str, float]:
    """(signal, value) a masquerade forges: its options, else the family's default."""
    family = spec.target.rsplit("_", 1)[0] if spec.target[-1].isdigit() else spec.target
    signal, value = MASQUERADE_DEFAULTS.get(family, ("", 0.0))
    if "signal" in KINDS[spec.kind] and spec.option("signal"):
        signal = spec.option("signal")
    if "value" in KINDS[spec.kind] and spec.option("value") is not None:
        value = spec.option("value")
    return signal, value


def _check_masquerade(r: TableReader, spec: FaultSpec, n: int) -> None:
    from bus.dbcgen import load_database  # the DBC says which signals a message has

    signal, _ = masquerade_target(spec)
    message = load_database(n).get_message_by_name(spec.target)
    names = [s.name for s in message.signals if s.name not in ("CRC", "Counter", "Cycle")]
    if not signal:
        raise r.fail("signal", f"{spec.target} has no default forged signal: give one of "
                               + ", ".join(names))
    if signal not in names:
        raise r.fail("signal", f"{signal!r} is no signal of {spec.target} (one of "
                               + ", ".join(names) + ")")
    if signal in ("Position", "Velocity"):  # offsets to the real value (hil.faults)
        return
    _, value = masquerade_target(spec)
    sig = message.get_signal_by_name(signal)
    lo, hi = sig.minimum, sig.maximum
    if lo is not None and hi is not None and not lo <= value <= hi:
        raise r.fail("value", f"{value:g} is outside {spec.target}.{signal}'s range "
                              f"[{lo:g}, {hi:g}] (the DBC's): no receiver could decode it")


def parse_option_text(text: str) -> dict[str, Any]:
    """``KIND:TARGET[,key=value...]`` -> the table a `[[fault]]` entry would be; values are
    read as TOML (numbers, true/false, quoted strings), anything else as a string."""
    head, *parts = [p.strip() for p in text.split(",")]
    kind, colon, target = head.partition(":")
    if not colon or not kind.strip() or not target.strip():
        raise ValueError(f"{text!r}: expected KIND:TARGET[,key=value...], e.g. "
                         "drop:ECU_State_3,start=1,duration=0.05")
    table: dict[str, Any] = {"kind": kind.strip(), "target": _toml_value(target.strip())}
    for part in parts:
        key, equals, value = part.partition("=")
        key = key.strip()
        if not equals or not key:
            raise ValueError(f"{text!r}: {part!r} is not key=value")
        if key in table:
            raise ValueError(f"{text!r}: {key!r} given twice")
        table[key] = _toml_value(value.strip())
    return table


def _toml_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def describe_kinds() -> Mapping[str, str]:
    """kind -> its options, for --help texts."""
    return {kind: ", ".join(k if v[1] is REQUIRED else f"{k}={v[1]!r}"
                            for k, v in opts.items()) or "-"
            for kind, opts in KINDS.items()}
