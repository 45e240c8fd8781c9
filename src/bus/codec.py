"""Strict, precompiled frame codec on top of a cantools database.

Why not ``Message.encode``/``decode`` directly: at a 1 ms cycle with ~40 frames per cycle
cantools' generic path (bitstruct, dict checks, choice handling) costs 7-10 µs per
encode+decode, before any E2E work; this codec does both with E2E in about 2.5 µs.
Here each message is compiled once into a generated Python function that works on the
payload as one little-endian 64-bit integer (shifts/masks, ``struct`` for IEEE floats),
with every constant inlined. The semantics are cantools' own, checked by a test against
cantools for every signal: raw = round-half-even((value - offset) / scale), value =
raw * scale + offset, range check against min/max with cantools' tolerance of
``|scale| * 1e-6``.

Strict means: a value outside [min, max], NaN, inf, a non-number, a missing or unknown
signal, a wrong DLC, an out-of-range received value or an unknown multiplexer page raise
:class:`~bus.errors.EncodeError` / :class:`~bus.errors.DecodeError` naming message,
signal and reason. CRC and Counter are never given by the caller: encode fills them via
E2E, decode checks them and reports the verdict in :class:`Decoded`.

A ``Codec`` holds E2E state (one sender and one receiver port per message), so every node
needs its own: use :meth:`Codec.clone`, which shares the compiled functions. Nodes that
share one codec (several receivers behind one Network) each take their own
:class:`RxPort` per frame ID with :meth:`Codec.new_port`: a port is one receiver's
E2E_P01Check state and E2E_SM for that ID. E2E is AUTOSAR Profile 1 (bus.e2e).
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import LinearIntegerConversion

from bus.e2e import (
    DATA_ID_MODE,
    CycleGuard,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    P01Config,
    SMConfig,
    SMState,
)
from bus.errors import CodecError, DecodeError, EncodeError, UnknownMessageError

E2E_SIGNALS = ("CRC", "Counter")
DATA_ID_ATTRIBUTE = "E2EDataID"
#: Optional database attributes naming the E2E configuration; if present they must match.
PROFILE_ATTRIBUTE, PROFILE = "E2EProfile", "PROFILE_01"
DATA_ID_MODE_ATTRIBUTE = "E2EDataIDMode"
#: E2E_SM configuration every receiver port gets unless told otherwise.
DEFAULT_SM = SMConfig()
FRAME_LENGTH = 8

Values = Mapping[str, Any]
EncodeFn = Callable[[Values], int]
DecodeFn = Callable[[int], dict[str, Any]]

_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")
_U64 = struct.Struct("<Q")
_FLOAT_MAX = {32: 3.4028234663852886e38, 64: 1.7976931348623157e308}


@dataclass(slots=True)
class Decoded:
    """One received frame: message name, physical values (no CRC/Counter) and E2E verdicts.

    ``e2e`` is the E2E_P01Check status of this frame; ``sm`` the receiver port's E2E_SM
    state after it (None if the port runs no SM). ``values`` is empty when the check
    failed (WRONGCRC): corrupt data is never handed on. ``lost`` is the number of frames
    the counter skipped (OKSOMELOST, SYNC or WRONGSEQUENCE; 0 otherwise). ``values`` is
    read-only: the receivers of one frame share it (copy it to change it).
    """

    name: str
    frame_id: int
    values: dict[str, Any]
    e2e: E2EStatus
    lost: int = 0
    sm: SMState | None = None

    @property
    def fresh(self) -> bool:
        """CRC good and not a repetition: new values (any status but WRONGCRC/REPEATED).

        Unchanged from before Profile 1: OKSOMELOST, SYNC and WRONGSEQUENCE frames are
        fresh, because their values are still newer than the last ones (unless a
        :class:`~bus.e2e.CycleGuard` says otherwise).
        """
        return self.e2e is not E2EStatus.WRONGCRC and self.e2e is not E2EStatus.REPEATED

    @property
    def valid(self) -> bool:
        """Fresh and the port's E2E_SM is VALID: what a consumer of cyclic data should use."""
        return self.sm is SMState.VALID and self.fresh


@dataclass(frozen=True, slots=True)
class _SignalPlan:
    """Everything the code generator needs to know about one signal."""

    name: str
    start: int
    length: int
    is_signed: bool
    is_float: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    lo: float  # minimum minus cantools' tolerance
    hi: float
    integer_conversion: bool  # LinearIntegerConversion: cantools' divmod path
    encode_raw_check: bool  # min/max do not guarantee the raw value fits the field
    decode_check: bool  # raw range is wider than min/max (or float): check on decode


def _plan(message: Message, signal: Signal) -> _SignalPlan:
    """Validate one signal for the fast codec and precompute its bounds."""
    where = f"{message.name}.{signal.name}"
    if signal.byte_order != "little_endian":
        raise CodecError(f"{where}: only little-endian (Intel) signals are supported")
    if signal.start + signal.length > 8 * FRAME_LENGTH:
        raise CodecError(f"{where}: does not fit in {FRAME_LENGTH} bytes")
    conversion = signal.conversion
    scale, offset, is_float = conversion.scale, conversion.offset, conversion.is_float
    if is_float and signal.length not in _FLOAT_MAX:
        raise CodecError(f"{where}: float signals must be 32 or 64 bits")
    if scale == 0:
        raise CodecError(f"{where}: scale 0")
    if is_float:
        raw_lo, raw_hi = -_FLOAT_MAX[signal.length], _FLOAT_MAX[signal.length]
    elif signal.is_signed:
        raw_lo, raw_hi = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << signal.length) - 1
    full = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
    minimum = full[0] if signal.minimum is None else signal.minimum
    maximum = full[1] if signal.maximum is None else signal.maximum
    if minimum > maximum:
        raise CodecError(f"{where}: minimum {minimum} > maximum {maximum}")
    tolerance = abs(scale) * 1e-6
    lo, hi = minimum - tolerance, maximum + tolerance
    if is_float:
        encode_raw_check = False
        decode_check = True  # NaN/inf can always arrive
    else:
        raws = sorted((round((lo - offset) / scale), round((hi - offset) / scale)))
        encode_raw_check = raws[0] < raw_lo or raws[1] > raw_hi
        decode_check = full[0] < lo or full[1] > hi
    return _SignalPlan(
        name=signal.name, start=signal.start, length=signal.length,
        is_signed=signal.is_signed, is_float=is_float, scale=scale, offset=offset,
        minimum=minimum, maximum=maximum, lo=lo, hi=hi,
        integer_conversion=isinstance(conversion, LinearIntegerConversion),
        encode_raw_check=encode_raw_check, decode_check=decode_check,
    )


def _lit(value: float) -> str:
    """Python literal for a bound; inf has no literal, so it goes through a global."""
    if isinstance(value, float) and math.isinf(value):
        return "_INF" if value > 0 else "(-_INF)"
    return repr(value)


def _raw_expr(p: _SignalPlan, v: str) -> str:
    """Expression for the raw field value of physical value ``v``, cantools' arithmetic."""
    if p.is_float:
        pack, unpack = ("_F32", "_U32") if p.length == 32 else ("_F64", "_U64")
        if p.scale == 1 and p.offset == 0:
            return f"{unpack}.unpack({pack}.pack({v}))[0]"
        return f"{unpack}.unpack({pack}.pack(({v} - {p.offset!r}) / {p.scale!r}))[0]"
    # float() first: round() of a numpy<2 scalar returns a numpy float, not an int.
    # Exact for every value a field of <= 53 bits can take; wider fields keep the value.
    x = f"float({v})" if p.length <= 53 else v
    if p.scale == 1 and p.offset == 0:
        return f"round({x})"
    if p.integer_conversion:
        return f"_int_raw({v}, {p.scale!r}, {p.offset!r})"
    if p.offset == 0:
        return f"round({x} / {p.scale!r})"
    return f"round(({x} - {p.offset!r}) / {p.scale!r})"


def _int_raw(value: float, scale: int, offset: int) -> int:
    """cantools' LinearIntegerConversion.numeric_scaled_to_raw, kept bit-identical."""
    raw = value - offset
    quotient, remainder = divmod(raw, scale)
    return round(quotient if remainder == 0 else raw / scale)


def _encoder_source(fn: str, plans: list[_SignalPlan]) -> str:
    """Source of ``fn(values) -> int``: payload with CRC/Counter bits zero."""
    lines = [f"def {fn}(values):", "    try:"]
    lines += [f"        v{i} = values[{p.name!r}]" for i, p in enumerate(plans)]
    lines += [
        "    except (KeyError, TypeError):",
        "        raise _keys(values) from None",
        f"    if len(values) != {len(plans)}:",
        "        raise _keys(values)",
        "    try:",
    ]
    terms = []
    for i, p in enumerate(plans):
        v = f"v{i}"
        lines.append(f"        if not {_lit(p.lo)} <= {v} <= {_lit(p.hi)}:")
        lines.append(f"            raise _range({p.name!r}, {v})")
        mask = (1 << p.length) - 1
        lines.append(f"        r{i} = {_raw_expr(p, v)}")
        if p.encode_raw_check:
            lo = -(1 << (p.length - 1)) if p.is_signed else 0
            hi = lo + mask
            lines.append(f"        if not {lo} <= r{i} <= {hi}:")
            lines.append(f"            raise _range({p.name!r}, {v})")
        raw = f"r{i}" if p.is_float or (not p.is_signed) else f"(r{i} & {mask:#x})"
        terms.append(f"({raw} << {p.start})" if p.start else raw)
    lines += [
        "    except (TypeError, OverflowError):  # EncodeError is a ValueError: not caught",
        "        raise _type(values) from None",
        f"    return {' | '.join(terms) if terms else '0'}",
    ]
    return "\n".join(lines) + "\n"


def _field_expr(p: _SignalPlan) -> str:
    """Expression extracting the raw field of ``p`` from the payload integer ``x``."""
    shifted = f"(x >> {p.start})" if p.start else "x"
    mask = (1 << p.length) - 1
    field = shifted if p.start + p.length == 64 else f"({shifted} & {mask:#x})"
    if p.is_float:
        pack, unpack = ("_U32", "_F32") if p.length == 32 else ("_U64", "_F64")
        return f"{unpack}.unpack({pack}.pack({field}))[0]"
    if p.is_signed:
        sign = 1 << (p.length - 1)
        return f"(({field} ^ {sign:#x}) - {sign:#x})"
    return field


def _decoder_source(fn: str, plans: list[_SignalPlan]) -> str:
    """Source of ``fn(x) -> dict``: physical values of every non-E2E signal."""
    lines = [f"def {fn}(x):"]
    items = []
    for i, p in enumerate(plans):
        expr = _field_expr(p)
        if not (p.scale == 1 and p.offset == 0):
            expr = f"{expr} * {p.scale!r}" + (f" + {p.offset!r}" if p.offset != 0 else "")
        lines.append(f"    v{i} = {expr}")
        if p.decode_check:
            lines.append(f"    if not {_lit(p.lo)} <= v{i} <= {_lit(p.hi)}:")
            lines.append(f"        raise _drange({p.name!r}, v{i})")
        items.append(f"{p.name!r}: v{i}")
    lines.append(f"    return {{{', '.join(items)}}}")
    return "\n".join(lines) + "\n"


def _describe(value: Any) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "NaN is not encodable"
    if isinstance(value, float) and math.isinf(value):
        return f"{value} is not encodable"
    return ""


class _Helpers:
    """Error builders the generated code calls on its (cold) failure paths."""

    def __init__(self, message: str, plans: list[_SignalPlan]) -> None:
        self.message = message
        self.plans = {p.name: p for p in plans}

    def keys(self, values: Any) -> EncodeError:
        if not isinstance(values, Mapping):
            return EncodeError(self.message, None,
                               f"values must be a mapping, got {type(values).__name__}")
        required = list(self.plans)
        for name in values:
            if name not in self.plans:
                why = "is set by E2E, do not pass it" if name in E2E_SIGNALS else "unknown signal"
                return EncodeError(self.message, str(name), f"{why} (expected {required})")
        missing = [n for n in required if n not in values]
        return EncodeError(self.message, missing[0] if missing else None,
                           f"missing signal (required {required})")

    def range(self, name: str, value: Any) -> EncodeError:
        p = self.plans[name]
        why = _describe(value) or f"{value!r} outside [{p.minimum}, {p.maximum}]"
        return EncodeError(self.message, name, why)

    def type(self, values: Mapping[str, Any]) -> EncodeError:
        for name in self.plans:
            value = values[name]
            if not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
                return EncodeError(self.message, name,
                                   f"expected a number, got {type(value).__name__}")
        return EncodeError(self.message, None, "values cannot be encoded")

    def decode_range(self, name: str, value: Any) -> DecodeError:
        p = self.plans[name]
        return DecodeError(self.message, name,
                           f"received {value!r} outside [{p.minimum}, {p.maximum}]")


@dataclass(frozen=True, slots=True)
class MessageCodec:
    """Compiled, stateless encoder/decoder of one message (shared between clones)."""

    name: str
    frame_id: int
    data_id: int
    signals: tuple[str, ...]  # physical signals, without CRC/Counter
    multiplexer: str | None
    encode_payload: EncodeFn  # values -> payload int, CRC/Counter bits zero
    decode_payload: DecodeFn  # payload int -> values


def _compile_page(message: Message, plans: list[_SignalPlan], tag: str) -> tuple[EncodeFn,
                                                                                  DecodeFn]:
    helpers = _Helpers(message.name, plans)
    namespace: dict[str, Any] = {
        "_F32": _F32, "_U32": _U32, "_F64": _F64, "_U64": _U64, "_INF": math.inf,
        "_int_raw": _int_raw, "_keys": helpers.keys, "_range": helpers.range,
        "_type": helpers.type, "_drange": helpers.decode_range,
    }
    source = _encoder_source("encode", plans) + _decoder_source("decode", plans)
    # Safe: DBC-derived names and numbers only enter the source through repr().
    exec(compile(source, f"<codec {message.name}{tag}>", "exec"), namespace)
    return namespace["encode"], namespace["decode"]


def _data_id(message: Message) -> int:
    attributes = message.dbc.attributes if message.dbc is not None else {}
    if DATA_ID_ATTRIBUTE not in attributes:
        raise CodecError(f"{message.name}: no {DATA_ID_ATTRIBUTE} attribute in the DBC")
    data_id = int(attributes[DATA_ID_ATTRIBUTE].value)
    if not 0 <= data_id <= 0xFFFF:
        raise CodecError(f"{message.name}: {DATA_ID_ATTRIBUTE} {data_id} is not 16-bit")
    return data_id


def _check_e2e_layout(message: Message) -> None:
    layout = {s.name: (s.start, s.length) for s in message.signals}
    if layout.get("CRC") != (0, 8) or layout.get("Counter") != (8, 4):
        raise CodecError(f"{message.name}: needs CRC at 0|8 and Counter at 8|4 for E2E")


def compile_message(message: Message) -> MessageCodec:
    """Generate the fast encoder/decoder of one cantools message."""
    if message.length != FRAME_LENGTH or message.is_container:
        raise CodecError(f"{message.name}: only {FRAME_LENGTH}-byte plain frames are supported")
    _check_e2e_layout(message)
    data_id = _data_id(message)
    payload = [s for s in message.signals if s.name not in E2E_SIGNALS]
    names = tuple(s.name for s in payload)
    muxes = [s for s in payload if s.is_multiplexer]
    if not muxes:
        encode, decode = _compile_page(message, [_plan(message, s) for s in payload], "")
        return MessageCodec(message.name, message.frame_id, data_id, names, None, encode,
                            _last_decoded(decode))
    if len(muxes) > 1 or any(s.multiplexer_signal not in (None, muxes[0].name) for s in payload):
        raise CodecError(f"{message.name}: only one level of multiplexing is supported")
    encode, decode = _compile_multiplexed(message, payload, muxes[0])
    return MessageCodec(message.name, message.frame_id, data_id, names, muxes[0].name,
                        encode, _last_decoded(decode))


def _last_decoded(decode: DecodeFn) -> DecodeFn:
    """`decode` remembering its last payload: every receiver of a frame decodes the same
    bytes one after the other (a state frame has n receivers), so all but the first get
    the first one's dict. The values are shared: receivers treat them as read-only."""
    last: list[tuple[int, dict[str, Any]] | None] = [None]

    def decode_last(x: int) -> dict[str, Any]:
        entry = last[0]  # one tuple, read and replaced atomically: thread-safe
        if entry is not None and entry[0] == x:
            return entry[1]
        values = decode(x)
        last[0] = (x, values)
        return values

    return decode_last


def _compile_multiplexed(
    message: Message, payload: list[Signal], mux: Signal
) -> tuple[EncodeFn, DecodeFn]:
    """One generated page codec per multiplexer value, picked by a dict lookup."""
    root = [s for s in payload if s.multiplexer_ids is None]
    page_ids = sorted({i for s in payload for i in (s.multiplexer_ids or ())})
    encoders: dict[int, EncodeFn] = {}
    decoders: dict[int, DecodeFn] = {}
    for page in page_ids:
        signals = root + [s for s in payload if page in (s.multiplexer_ids or ())]
        plans = [_plan(message, s) for s in signals]
        encoders[page], decoders[page] = _compile_page(message, plans, f" m{page}")
    shift, mask = mux.start, (1 << mux.length) - 1
    name, selector = message.name, mux.name

    def encode(values: Values) -> int:
        try:
            page_encoder = encoders[values[selector]]
        except KeyError:
            if isinstance(values, Mapping) and selector in values:
                raise EncodeError(name, selector,
                                  f"{values[selector]!r} is not a page {page_ids}") from None
            raise EncodeError(name, selector, "missing multiplexer signal") from None
        except TypeError:
            raise EncodeError(name, selector, "multiplexer value must be an int") from None
        return page_encoder(values)

    def decode(x: int) -> dict[str, Any]:
        index = (x >> shift) & mask
        try:
            page_decoder = decoders[index]
        except KeyError:
            raise DecodeError(name, selector,
                              f"received page {index}, expected one of {page_ids}") from None
        return page_decoder(x)

    return encode, decode


class _Tx:
    """Per-message transmit state: compiled encoder plus its E2E sender."""

    __slots__ = ("encode", "sender")

    def __init__(self, codec: MessageCodec) -> None:
        self.encode = codec.encode_payload
        self.sender = E2ESender(codec.data_id)


class RxPort:
    """One receiver's checked view of one frame ID: compiled decoder + its own E2E state.

    ``receiver`` is the :class:`~bus.e2e.E2EReceiver` (E2E_P01Check state and E2E_SM) of
    this receiver for this ID. Get one per (receiver, frame ID) from :meth:`Codec.new_port`
    when several receivers share a codec; :meth:`Codec.decode` uses the codec's own.
    """

    __slots__ = ("decode_payload", "frame_id", "name", "receiver")

    def __init__(self, codec: MessageCodec, p01: P01Config | None,
                 sm: SMConfig | None) -> None:
        self.name = codec.name
        self.frame_id = codec.frame_id
        self.decode_payload = codec.decode_payload
        self.receiver = E2EReceiver(codec.data_id, p01, sm=sm)

    def decode(self, data: bytes | bytearray) -> Decoded:
        """Check E2E, then decode (as :meth:`Codec.decode`, with this port's state)."""
        if len(data) != FRAME_LENGTH:
            raise DecodeError(self.name, None, f"DLC {len(data)}, expected {FRAME_LENGTH}")
        x = int.from_bytes(data, "little")
        receiver = self.receiver
        status = receiver.check_int(x)
        sm = receiver.sm
        state = sm.state if sm is not None else None
        if status is _WRONGCRC:
            return Decoded(self.name, self.frame_id, {}, status, 0, state)
        return Decoded(self.name, self.frame_id, self.decode_payload(x), status, receiver.lost,
                       state)

    def no_new_data(self) -> SMState | None:
        """The frame was due this cycle and did not come: E2E_P01Check without data."""
        self.receiver.no_new_data()
        return self.receiver.sm_state


_WRONGCRC = E2EStatus.WRONGCRC


def _check_profile(db: Database) -> None:
    """Refuse a DBC that declares an E2E configuration this codec does not implement."""
    attributes = db.dbc.attributes if db.dbc is not None else {}
    for name, expected in ((PROFILE_ATTRIBUTE, PROFILE), (DATA_ID_MODE_ATTRIBUTE, DATA_ID_MODE)):
        if name in attributes and attributes[name].value != expected:
            raise CodecError(f"DBC attribute {name} is {attributes[name].value!r}; this codec "
                             f"implements only {expected!r}")


class Codec:
    """Strict codec of a whole database with per-message E2E state (one per node).

    ``p01``/``sm``: the E2E_P01Check and E2E_SM configuration of every receiver port
    (defaults: :class:`~bus.e2e.P01Config`, :data:`DEFAULT_SM`; ``sm=None``: no SM).
    """

    def __init__(self, db: Database, *, p01: P01Config | None = None,
                 sm: SMConfig | None = DEFAULT_SM,
                 _compiled: tuple[MessageCodec, ...] | None = None) -> None:
        self.db = db
        if _compiled is None:
            _check_profile(db)
            for message in db.messages:
                if message.is_extended_frame:
                    raise CodecError(f"{message.name}: only 11-bit IDs are supported")
            _compiled = tuple(compile_message(m) for m in db.messages)
        self._compiled = _compiled
        self.p01 = p01 if p01 is not None else P01Config()
        self.sm = sm
        self._by_name = {c.name: c for c in _compiled}
        self._by_id = {c.frame_id: c for c in _compiled}
        self._tx = {c.name: _Tx(c) for c in _compiled}
        self._rx = {c.frame_id: RxPort(c, self.p01, sm) for c in _compiled}

    @classmethod
    def for_carriages(cls, n: int | None = None) -> Codec:
        """Codec of the generated train database for n carriages (default 6)."""
        return _train_codec(n).clone()

    def clone(self) -> Codec:
        """Same compiled messages and E2E configuration, fresh E2E state: one per node."""
        return Codec(self.db, p01=self.p01, sm=self.sm, _compiled=self._compiled)

    @property
    def messages(self) -> tuple[MessageCodec, ...]:
        """Compiled messages in database order."""
        return self._compiled

    def message(self, key: str | int) -> MessageCodec:
        """Compiled message by name or frame ID."""
        found = self._by_name.get(key) if isinstance(key, str) else self._by_id.get(key)
        if found is None:
            raise UnknownMessageError(key if isinstance(key, str) else f"frame ID {key:#x}")
        return found

    def frame_id(self, name: str) -> int:
        """Frame ID of a message name."""
        return self.message(name).frame_id

    def __contains__(self, key: object) -> bool:
        return key in self._by_name or key in self._by_id

    def sender(self, name: str) -> E2ESender:
        """E2E sender state of a message (e.g. to inspect the next counter)."""
        self.message(name)
        return self._tx[name].sender

    def receiver(self, frame_id: int) -> E2EReceiver:
        """E2E receiver state of this codec's own port for a frame ID (e.g. to reset it)."""
        return self.port(frame_id).receiver

    def port(self, frame_id: int) -> RxPort:
        """This codec's own receiver port of a frame ID (the one :meth:`decode` uses)."""
        self.message(frame_id)
        return self._rx[frame_id]

    def new_port(self, frame_id: int, *, p01: P01Config | None = None,
                 sm: SMConfig | None = DEFAULT_SM) -> RxPort:
        """A new, independent receiver port: one per (receiver, frame ID) on a shared codec.

        ``p01`` defaults to this codec's configuration; ``sm`` to :data:`DEFAULT_SM`.
        """
        return RxPort(self.message(frame_id), p01 if p01 is not None else self.p01, sm)

    def no_new_data(self, frame_id: int) -> SMState | None:
        """Tell this codec's own port that the frame was due and did not come."""
        return self.port(frame_id).no_new_data()

    def cycle_bits(self, frame_id: int) -> int | None:
        """Width of the message's ``Cycle`` signal (7, 8 or 16), None if it has none."""
        message = self.db.get_message_by_frame_id(self.message(frame_id).frame_id)
        for signal in message.signals:
            if signal.name == "Cycle":
                return int(signal.length)
        return None

    def cycle_guard(self, frame_id: int) -> CycleGuard:
        """A :class:`~bus.e2e.CycleGuard` sized to the message's Cycle signal; the pages
        of a multiplexed message share their cycle, so for those equal cycles pass."""
        bits = self.cycle_bits(frame_id)
        if bits is None:
            raise CodecError(f"{self.message(frame_id).name} has no Cycle signal")
        return CycleGuard(bits, allow_equal=self.message(frame_id).multiplexer is not None)

    def encode(self, name: str, values: Values) -> bytes:
        """8-byte payload of ``values`` (all physical signals, no CRC/Counter), E2E-protected."""
        try:
            tx = self._tx[name]
        except KeyError:
            raise UnknownMessageError(str(name)) from None
        return tx.sender.protect_int(tx.encode(values)).to_bytes(FRAME_LENGTH, "little")

    def decode(self, frame_id: int, data: bytes | bytearray) -> Decoded:
        """Check E2E (this codec's port), then decode. E2E verdicts are reported in the
        result (a failed check gives empty ``values``), never raised; a wrong DLC or
        invalid content raises DecodeError (after the check: its state has moved on)."""
        try:
            rx = self._rx[frame_id]
        except KeyError:
            raise UnknownMessageError(f"frame ID {frame_id:#x}") from None
        if len(data) != FRAME_LENGTH:
            raise DecodeError(rx.name, None, f"DLC {len(data)}, expected {FRAME_LENGTH}")
        x = int.from_bytes(data, "little")
        receiver = rx.receiver
        status = receiver.check_int(x)
        sm = receiver.sm
        state = sm.state if sm is not None else None
        if status is _WRONGCRC:
            return Decoded(rx.name, frame_id, {}, status, 0, state)
        return Decoded(rx.name, frame_id, rx.decode_payload(x), status, receiver.lost, state)

    def quantise(self, name: str, values: Values) -> dict[str, Any]:
        """``decode(encode(values)).values`` without touching E2E state: what the bus delivers."""
        try:
            message = self._by_name[name]
        except KeyError:
            raise UnknownMessageError(str(name)) from None
        return message.decode_payload(message.encode_payload(values))

    def frame_ids(self, names: Iterable[str]) -> list[int]:
        """Frame IDs of several message names (for kernel filters)."""
        return [self.frame_id(n) for n in names]


@functools.lru_cache(maxsize=8)
def _train_codec(n: int | None) -> Codec:
    """The generated database of n carriages, compiled once per process: generating and
    parsing the DBC takes about 1.5 s at n = 64, the compiled codec is stateless, and every
    caller gets a clone with its own E2E state."""
    from bus.dbcgen import load_database  # local: keep codec importable without dbcgen

    return Codec(load_database(n))
