"""Strict codec: bit-identical to cantools, range edges, strictness, E2E integration."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from cantools.database.can import Database, Message, Signal

from bus import layout
from bus.codec import Codec
from bus.dbcgen import load_database
from bus.e2e import E2ESender, E2EStatus, SMState
from bus.errors import CodecError, DecodeError, EncodeError, UnknownMessageError


@pytest.fixture(scope="module")
def db() -> Database:
    return load_database(6)


@pytest.fixture
def codec(db: Database) -> Codec:
    return Codec(db)


def _pages(message: Message) -> list[int | None]:
    mux = [s for s in message.signals if s.is_multiplexer]
    if not mux:
        return [None]
    return sorted({i for s in message.signals for i in (s.multiplexer_ids or ())})


def _page_signals(message: Message, page: int | None) -> list[Signal]:
    return [
        s for s in message.signals
        if s.name not in ("CRC", "Counter")
        and (s.multiplexer_ids is None or page in s.multiplexer_ids)
    ]


def _all_cases(db: Database) -> list[tuple[Message, int | None]]:
    return [(m, page) for m in db.messages for page in _pages(m)]


def _step(s: Signal) -> float:
    return s.scale if not s.is_float else 64.0  # float32 spacing at 1e9 is 64


def _mid(s: Signal, page: int | None) -> float:
    if s.is_multiplexer:
        return page
    if s.scale == 1 and not s.is_float:
        return int((s.minimum + s.maximum) // 2)
    return 0.5 * (s.minimum + s.maximum) + s.scale


def _random(s: Signal, page: int | None, rng: random.Random) -> float:
    if s.is_multiplexer:
        return page
    if s.is_float:
        return rng.uniform(s.minimum, s.maximum) * rng.choice([1.0, 1e-3, 1e-7])
    if s.scale == 1:
        return rng.randint(int(s.minimum), int(s.maximum))
    return rng.uniform(s.minimum, s.maximum)


def test_cases_cover_every_multiplexer_page(db: Database) -> None:
    pages = {}
    for message, page in _all_cases(db):
        pages.setdefault(message.name, []).append(page)
    assert pages["ECU_Diag_1"] == [0, 1, 2, 3]
    assert pages["PLANT_RunInfo"] == list(range(8)) == [int(p) for p in layout.InfoPage]
    assert pages["PLANT_Control"] == [None]
    assert len(pages) == len(db.messages)


def test_matches_cantools_for_random_values_of_every_signal(db: Database) -> None:
    codec = Codec(db)
    rng = random.Random(2024)
    for message, page in _all_cases(db):
        for _ in range(150):
            values = {s.name: _random(s, page, rng) for s in _page_signals(message, page)}
            ours = codec.encode(message.name, values)
            reference = message.encode(
                {**values, "CRC": ours[0], "Counter": ours[1] & 0xF}, strict=True
            )
            assert ours == reference, (message.name, values)
            expected = message.decode(ours, decode_choices=False)
            del expected["CRC"], expected["Counter"]
            got = codec.decode(message.frame_id, ours).values
            assert got == expected, (message.name, values)
            assert {k: type(v) for k, v in got.items()} == {k: type(v) for k, v in expected.items()}


def test_round_trip_at_range_edges(db: Database) -> None:
    codec = Codec(db)
    for message, page in _all_cases(db):
        signals = _page_signals(message, page)
        for s in signals:
            if s.is_multiplexer:
                continue
            edges = [s.minimum, s.maximum, s.minimum + _step(s), s.maximum - _step(s)]
            if s.minimum <= 0 <= s.maximum:
                edges.append(0)
            for edge in edges:
                values = {t.name: _mid(t, page) for t in signals}
                values[s.name] = edge
                got = codec.quantise(message.name, values)[s.name]
                expected = pytest.approx(edge, rel=6e-8, abs=s.scale * 1e-6)
                assert got == expected, (message.name, s.name)
                data = codec.encode(message.name, values)
                assert codec.decode(message.frame_id, data).values[s.name] == got


def test_out_of_range_nan_and_inf_raise(db: Database) -> None:
    codec = Codec(db)
    for message, page in _all_cases(db):
        signals = _page_signals(message, page)
        for s in signals:
            if s.is_multiplexer:
                continue
            bad = [s.minimum - _step(s), s.maximum + _step(s), math.nan, math.inf, -math.inf]
            for value in bad:
                values = {t.name: _mid(t, page) for t in signals}
                values[s.name] = value
                with pytest.raises(EncodeError) as info:
                    codec.encode(message.name, values)
                assert (info.value.message, info.value.signal) == (message.name, s.name)
                assert message.name in str(info.value) and s.name in str(info.value)


def test_nan_message_says_nan(codec: Codec) -> None:
    with pytest.raises(EncodeError, match="NaN"):
        codec.encode("ECU_Command_1", {"Status": 0, "Cycle": 1, "BrakeForce": float("nan")})


def test_missing_unknown_and_e2e_signals(codec: Codec) -> None:
    good = {"Status": 0, "Cycle": 1, "BrakeForce": 10.0}
    with pytest.raises(EncodeError, match="missing") as info:
        codec.encode("ECU_Command_1", {"Status": 0, "Cycle": 1})
    assert info.value.signal == "BrakeForce"
    with pytest.raises(EncodeError, match="unknown signal") as info:
        codec.encode("ECU_Command_1", {**good, "Brake": 1.0})
    assert info.value.signal == "Brake"
    with pytest.raises(EncodeError, match="set by E2E"):
        codec.encode("ECU_Command_1", {**good, "Counter": 1})
    with pytest.raises(EncodeError, match="unknown signal"):
        codec.encode("ECU_Command_1", {"Status": 0, "Cycle": 1, "Brake": 1.0})
    with pytest.raises(EncodeError, match="expected a number") as info:
        codec.encode("ECU_Command_1", {**good, "BrakeForce": "10"})
    assert info.value.signal == "BrakeForce"
    with pytest.raises(EncodeError, match="mapping"):
        codec.encode("ECU_Command_1", [1, 2, 3])  # type: ignore[arg-type]
    with pytest.raises(UnknownMessageError):
        codec.encode("NoSuchMessage", good)


def test_multiplexer_strictness(codec: Codec) -> None:
    with pytest.raises(EncodeError, match="page") as info:
        codec.encode("ECU_Diag_1", {"DiagIndex": 4, "Cycle": 0, "PhiHat": 1.0})
    assert info.value.signal == "DiagIndex"
    with pytest.raises(EncodeError, match="missing multiplexer"):
        codec.encode("ECU_Diag_1", {"Cycle": 0, "PhiHat": 1.0})
    with pytest.raises(EncodeError, match="unknown signal") as info:
        codec.encode("ECU_Diag_1", {"DiagIndex": 1, "Cycle": 0, "PhiHat": 1.0})
    assert info.value.signal == "PhiHat"
    out = codec.quantise("ECU_Diag_1", {"DiagIndex": layout.DiagIndex.U_POTENTIAL,
                                        "Cycle": 9, "UPotential": -2.5})
    assert out == {"DiagIndex": 2, "Cycle": 9, "UPotential": -2.5}


@pytest.mark.parametrize("page", list(layout.InfoPage))
def test_run_info_page_round_trips(codec: Codec, db: Database, page: layout.InfoPage) -> None:
    signal, unit, _ = layout.INFO_SIGNALS[page]
    message = db.get_message_by_name(layout.RUN_INFO)
    assert message.get_signal_by_name(signal).unit == unit
    value = -0.0125 if page is layout.InfoPage.CURVE_DECEL else 41234.567
    values = {"InfoPage": page, "Index": 0 if page <= layout.InfoPage.BAND_HIGH else 5,
              signal: value}
    rx = codec.clone()
    data = codec.encode(layout.RUN_INFO, values)
    decoded = rx.decode(layout.RUN_INFO_ID, data)
    assert (decoded.name, decoded.e2e) == (layout.RUN_INFO, E2EStatus.INITIAL)
    expected = {"InfoPage": int(page), "Index": values["Index"],
                signal: float(np.float32(value))}
    assert decoded.values == expected
    assert codec.quantise(layout.RUN_INFO, values) == expected
    reference = message.decode(data, decode_choices=False)
    del reference["CRC"], reference["Counter"]
    assert reference == expected
    other = layout.INFO_SIGNALS[layout.InfoPage((page + 1) % 8)][0]
    with pytest.raises(EncodeError, match="unknown signal") as info:
        codec.encode(layout.RUN_INFO, {"InfoPage": page, "Index": 1, other: value})
    assert info.value.signal == other


@pytest.mark.parametrize("bad", [8, 9, 15, 16, -1])
def test_run_info_rejects_page_beyond_7(codec: Codec, db: Database, bad: int) -> None:
    with pytest.raises(EncodeError, match="page") as info:
        codec.encode(layout.RUN_INFO, {"InfoPage": bad, "Index": 0, "CurveV0": 1.0})
    assert (info.value.message, info.value.signal) == (layout.RUN_INFO, "InfoPage")
    assert codec.sender(layout.RUN_INFO).counter == 0  # nothing was sent
    if 8 <= bad <= 15:  # representable in the 4-bit field: a forged frame must not decode
        did = db.get_message_by_name(layout.RUN_INFO).dbc.attributes["E2EDataID"].value
        with pytest.raises(DecodeError, match=f"page {bad}") as dinfo:
            codec.decode(layout.RUN_INFO_ID, _forge(did, bad << 12 | 1 << 16))
        assert (dinfo.value.message, dinfo.value.signal) == (layout.RUN_INFO, "InfoPage")


def test_wrong_dlc_and_unknown_id(codec: Codec) -> None:
    data = codec.encode("PLANT_Sensor_1", {"Cycle": 1, "AdhesionLimited": 0, "Velocity": 1.0,
                                             "Position": 2.0})
    with pytest.raises(DecodeError, match="DLC 7") as info:
        codec.decode(0x100, data[:7])
    assert info.value.message == "PLANT_Sensor_1"
    with pytest.raises(DecodeError, match="DLC 9"):
        codec.decode(0x100, data + b"\x00")
    with pytest.raises(UnknownMessageError):
        codec.decode(0x7FF, data)


def _forge(data_id: int, x: int) -> bytes:
    return E2ESender(data_id).protect_int(x).to_bytes(8, "little")


def test_decode_rejects_out_of_range_and_unknown_page(codec: Codec, db: Database) -> None:
    control = db.get_message_by_name("PLANT_Control")
    did = control.dbc.attributes["E2EDataID"].value
    bad_state = 7 << 12 | 6 << 16 | 1000 << 24
    with pytest.raises(DecodeError, match="RunState"):
        codec.decode(0x10, _forge(did, bad_state))
    diag_id = db.get_message_by_name("ECU_Diag_1").dbc.attributes["E2EDataID"].value
    with pytest.raises(DecodeError, match="page 5"):
        codec.decode(0x600, _forge(diag_id, 5 << 12))
    nan_bits = int.from_bytes(np.float32("nan").tobytes(), "little")
    cmd_id = db.get_message_by_name("ECU_Command_1").dbc.attributes["E2EDataID"].value
    with pytest.raises(DecodeError, match="BrakeForce"):
        codec.decode(layout.command_id(1), _forge(cmd_id, nan_bits << 32))


def test_e2e_through_codec(db: Database) -> None:
    tx, rx = Codec(db), Codec(db).clone()
    values = {"Cycle": 5, "AdhesionLimited": 1, "Velocity": 10.0, "Position": 3.0}
    frames = [tx.encode("PLANT_Sensor_2", values) for _ in range(4)]
    assert [f[1] & 0xF for f in frames] == [0, 1, 2, 3]
    assert rx.decode(0x101, frames[0]).e2e is E2EStatus.INITIAL
    assert rx.decode(0x101, frames[1]).e2e is E2EStatus.OK
    assert rx.decode(0x101, frames[1]).e2e is E2EStatus.REPEATED
    # Profile 1: every check (the REPEATED one too) widens MaxDeltaCounter by one, so the
    # gap of one frame after it is within the limit
    gap = rx.decode(0x101, frames[3])
    assert (gap.e2e, gap.lost, gap.fresh) == (E2EStatus.OKSOMELOST, 1, True)
    corrupt = bytearray(frames[3])
    corrupt[5] ^= 0x10
    bad = rx.decode(0x101, corrupt)
    assert (bad.e2e, bad.values, bad.fresh) == (E2EStatus.WRONG_CRC, {}, False)


def test_codec_gap_without_checks_in_between_is_wrong_sequence(db: Database) -> None:
    tx, rx = Codec(db), Codec(db)
    values = {"Cycle": 5, "AdhesionLimited": 1, "Velocity": 10.0, "Position": 3.0}
    frames = [tx.encode("PLANT_Sensor_2", values) for _ in range(5)]
    rx.decode(0x101, frames[0])
    gap = rx.decode(0x101, frames[2])
    assert (gap.e2e, gap.lost, gap.fresh) == (E2EStatus.WRONGSEQUENCE, 1, True)
    assert rx.decode(0x101, frames[3]).e2e is E2EStatus.SYNC  # resynchronised on counter 2
    assert rx.decode(0x101, frames[4]).e2e is E2EStatus.OK


def test_quantise_leaves_e2e_state_alone(codec: Codec) -> None:
    values = {"Cycle": 1, "AdhesionLimited": 0, "Velocity": 1.23456789, "Position": -0.00005}
    assert codec.quantise("PLANT_Sensor_1", values) == {
        "Cycle": 1, "AdhesionLimited": 0,
        "Velocity": 12346 * 1e-4, "Position": 0.0  # -0.5 raw: half-even -> 0
    }
    assert codec.sender("PLANT_Sensor_1").counter == 0
    with pytest.raises(EncodeError):
        codec.quantise("PLANT_Sensor_1", {**values, "Velocity": 60.0})


def test_accepts_numpy_and_intenum(codec: Codec) -> None:
    values = {"RunState": layout.RunState.RUNNING, "Carriages": np.int64(6),
              "CyclePeriod": 1000, "Mode": layout.Mode.LOCKSTEP, "Cycle": np.uint16(3)}
    out = codec.quantise("PLANT_Control", values)
    assert out == {"RunState": 2, "Carriages": 6, "CyclePeriod": 1000, "Mode": 0, "Cycle": 3}
    assert all(type(v) is int for v in out.values())
    sensor = {"Cycle": 0, "AdhesionLimited": np.uint8(1), "Velocity": np.float64(1.5),
              "Position": np.float32(2.25)}
    assert codec.quantise("PLANT_Sensor_1", sensor) == {"Cycle": 0, "AdhesionLimited": 1,
                                                        "Velocity": 1.5, "Position": 2.25}


@pytest.mark.parametrize("name", ["PLANT_Sensor_1", "ECU_State_3"])
def test_adhesion_flag_and_7_bit_cycle(codec: Codec, db: Database, name: str) -> None:
    rx = codec.clone()
    frame_id = db.get_message_by_name(name).frame_id
    base = {"Cycle": 127, "Velocity": -1.5, "Position": 2.25}
    for flag in (0, 1):
        data = codec.encode(name, {**base, "AdhesionLimited": flag})
        assert (data[2] >> 3) & 1 == flag  # bit 19 = B2 bit 3
        assert (data[1] >> 4) | (data[2] & 0x7) << 4 == 127  # Cycle in bits 12..18
        assert rx.decode(frame_id, data).values == {**base, "AdhesionLimited": flag}
    with pytest.raises(EncodeError) as info:
        codec.encode(name, {**base, "AdhesionLimited": 2})
    assert (info.value.message, info.value.signal) == (name, "AdhesionLimited")
    with pytest.raises(EncodeError) as info:
        codec.encode(name, {**base, "Cycle": 128, "AdhesionLimited": 0})
    assert (info.value.message, info.value.signal) == (name, "Cycle")
    with pytest.raises(EncodeError, match="missing") as info:
        codec.encode(name, base)
    assert info.value.signal == "AdhesionLimited"


def test_command_and_diag_cycle_stay_8_bit(codec: Codec) -> None:
    assert codec.quantise("ECU_Command_1", {"Status": 0, "Cycle": 255, "BrakeForce": 1.0})[
        "Cycle"] == 255
    diag = {"DiagIndex": 0, "Cycle": 255, "PhiHat": 1.0}
    assert codec.quantise("ECU_Diag_1", diag)["Cycle"] == 255
    with pytest.raises(EncodeError):
        codec.encode("ECU_Command_1", {"Status": 0, "Cycle": 256, "BrakeForce": 1.0})


def test_clone_has_independent_e2e_state(codec: Codec) -> None:
    clone = codec.clone()
    values = {"NodeState": 1, "Carriage": 1, "ProtocolVersion": 1}
    codec.encode("ECU_Status_1", values)
    assert codec.sender("ECU_Status_1").counter == 1
    assert clone.sender("ECU_Status_1").counter == 0
    assert clone.messages is codec.messages


def test_train_codecs_share_compiled_messages_not_e2e_state() -> None:
    a, b = Codec.for_carriages(4), Codec.for_carriages(4)
    assert a.messages is b.messages  # generated and compiled once per process
    a.encode("ECU_Status_1", {"NodeState": 1, "Carriage": 1, "ProtocolVersion": 1})
    assert (a.sender("ECU_Status_1").counter, b.sender("ECU_Status_1").counter) == (1, 0)


def test_receivers_of_the_same_bytes_get_the_same_values(codec: Codec) -> None:
    """Decoding remembers the last payload per message (a frame's receivers decode the
    same bytes in a row); new bytes decode anew."""
    tx = codec.clone()
    frames = [tx.encode("ECU_Command_1", {"Status": 0, "Cycle": c, "BrakeForce": f})
              for c, f in ((1, 10.0), (2, -20.5))]
    ports = [codec.new_port(layout.command_id(1)) for _ in range(3)]
    for data in frames:
        got = [p.decode(data) for p in ports]
        assert all(d.values == got[0].values for d in got)
    assert got[0].values["BrakeForce"] == -20.5 and got[0].values["Cycle"] == 2
    message = codec.message("ECU_Command_1")
    x = int.from_bytes(frames[0], "little")
    assert message.decode_payload(x) == message.decode_payload(x)
    assert message.decode_payload(x)["BrakeForce"] == 10.0


def test_rejects_databases_it_cannot_protect() -> None:
    db = load_database(2)
    db.messages[0].dbc.attributes.pop("E2EDataID")
    with pytest.raises(CodecError, match="E2EDataID"):
        Codec(db)


def test_decoded_carries_the_sm_state_and_valid(db: Database) -> None:
    tx, rx = Codec(db), Codec(db)
    values = {"Status": 0, "Cycle": 1, "BrakeForce": 1.0}
    got = [rx.decode(layout.command_id(1), tx.encode("ECU_Command_1", values)) for _ in range(5)]
    assert [d.sm for d in got] == [SMState.INIT] * 3 + [SMState.VALID] * 2
    assert [d.valid for d in got] == [False] * 3 + [True] * 2
    assert all(d.fresh for d in got)
    for _ in range(4):  # the frame was due four times and did not come
        state = rx.no_new_data(layout.command_id(1))
    assert state is SMState.INVALID
    late = rx.decode(layout.command_id(1), tx.encode("ECU_Command_1", values))
    assert (late.e2e, late.sm, late.fresh, late.valid) == (E2EStatus.SYNC, SMState.INVALID,
                                                           True, False)
    plain = Codec(db, sm=None)
    assert plain.decode(layout.command_id(1), tx.encode("ECU_Command_1", values)).sm is None


def test_each_receiver_port_has_its_own_e2e_state(db: Database) -> None:
    """Receivers sharing one codec: each takes its own port per frame ID."""
    tx, shared = Codec(db), Codec(db)
    ecu2, ecu3 = shared.new_port(layout.state_id(1)), shared.new_port(layout.state_id(1))
    values = {"Cycle": 1, "AdhesionLimited": 0, "Velocity": 1.0, "Position": 2.0}
    frame = tx.encode("ECU_State_1", values)
    assert ecu2.decode(frame).e2e is E2EStatus.INITIAL
    assert ecu3.decode(frame).e2e is E2EStatus.INITIAL  # not REPEATED: its own counter
    assert shared.decode(layout.state_id(1), frame).e2e is E2EStatus.INITIAL  # the codec's own port
    assert ecu2.decode(frame).e2e is E2EStatus.REPEATED
    state1 = layout.state_id(1)
    assert shared.port(state1) is shared.port(state1) and shared.port(state1) is not ecu2
    assert shared.receiver(layout.state_id(1)) is shared.port(layout.state_id(1)).receiver
    assert ecu3.no_new_data() is SMState.INIT
    with pytest.raises(DecodeError, match="DLC 7"):
        ecu2.decode(frame[:7])
    with pytest.raises(UnknownMessageError):
        shared.new_port(0x7FF)
    clone = shared.clone()
    assert (clone.p01, clone.sm) == (shared.p01, shared.sm)


def test_cycle_guard_sized_from_the_dbc(codec: Codec) -> None:
    ids = (0x10, 0x11, 0x100, layout.state_id(1), layout.command_id(1), 0x600, 0x700)
    assert [codec.cycle_bits(i) for i in ids] == [
        16, None, 7, 7, 8, 8, None]
    sensor, diag = codec.cycle_guard(0x100), codec.cycle_guard(0x600)
    assert (sensor.bits, sensor.allow_equal, diag.bits, diag.allow_equal) == (7, False, 8, True)
    with pytest.raises(CodecError, match="no Cycle"):
        codec.cycle_guard(0x700)


def test_rejects_a_dbc_declaring_another_e2e_configuration() -> None:
    db = load_database(2)
    db.dbc.attributes["E2EDataIDMode"].value = "NIBBLE"
    with pytest.raises(CodecError, match="E2EDataIDMode"):
        Codec(db)
