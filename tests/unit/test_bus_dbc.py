"""DBC generator: committed file, sizes, attributes, and cantools' own strict codec."""

from __future__ import annotations

import random
from pathlib import Path

import cantools
import numpy as np
import pytest

from bus import layout
from bus.dbcgen import carriages_of, generate_dbc, load_database, main
from bus.errors import DbcError

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "dbc" / "train.dbc"
#: Physical signals and their units; every other signal is a dimensionless count/enum.
UNITS = {
    "Velocity": "m/s", "Position": "m", "CyclePeriod": "us", "BrakeForce": "N",
    "PhiHat": "N", "UConsensus": "N", "UPotential": "N", "UDisturbance": "N",
    "CurveV0": "m/s", "CurveDecel": "m/s2", "BandLow": "m", "BandHigh": "m", "Gap": "m",
    "Mass": "kg", "Stiffness": "N/m", "Hardening": "1/m2",
}
#: PLANT_RunInfo page -> the float signal it carries (written out, not taken from layout).
RUN_INFO_PAGES = {
    0: "CurveV0", 1: "CurveDecel", 2: "BandLow", 3: "BandHigh",
    4: "Gap", 5: "Mass", 6: "Stiffness", 7: "Hardening",
}


def test_committed_dbc_is_generate_dbc_6() -> None:
    assert COMMITTED.read_text(encoding="ascii") == generate_dbc(6), (
        "dbc/train.dbc is stale: python -m bus.dbcgen --carriages 6 -o dbc/train.dbc"
    )


def test_generation_is_deterministic() -> None:
    assert generate_dbc(6) == generate_dbc(6)
    assert generate_dbc(6, cycle_ms=10) != generate_dbc(6)


@pytest.mark.parametrize("n", [2, 6, 16, 32, 33, 64])
def test_generate_and_load(n: int) -> None:
    db = load_database(n)
    assert carriages_of(db) == n
    assert len(db.messages) == 2 + 5 * n
    assert [node.name for node in db.nodes] == ["PLANT"] + [f"ECU{k}" for k in range(1, n + 1)]
    ids = [m.frame_id for m in db.messages]
    assert len(set(ids)) == len(ids)
    assert all(i < 0x800 and not m.is_extended_frame for i, m in zip(ids, db.messages,
                                                                     strict=True))


@pytest.mark.parametrize("n", [1, 65, 0, -1])
def test_bad_carriage_count(n: int) -> None:
    with pytest.raises(ValueError, match="carriages"):
        generate_dbc(n)


def test_ids_and_names_follow_layout() -> None:
    db = load_database(6)
    assert db.get_message_by_name("PLANT_Control").frame_id == 0x010
    run_info = db.get_message_by_name("PLANT_RunInfo")
    assert run_info.frame_id == 0x011 == layout.RUN_INFO_ID
    assert run_info.senders == ["PLANT"]
    assert run_info.receivers == {f"ECU{j}" for j in range(1, 7)}
    assert (run_info.cycle_time, run_info.send_type) == (100, "CyclicAndSpontaneous")
    for k in range(1, 7):
        assert db.get_message_by_name(layout.sensor(k)).frame_id == 0x100 + k - 1
        assert db.get_message_by_name(layout.state(k)).frame_id == layout.STATE_BASE + k - 1
        assert db.get_message_by_name(layout.command(k)).frame_id == layout.COMMAND_BASE + k - 1
        assert db.get_message_by_name(layout.diag(k)).frame_id == 0x600 + k - 1
        assert db.get_message_by_name(layout.status(k)).frame_id == 0x700 + k - 1
        assert db.get_message_by_name(layout.state(k)).senders == [f"ECU{k}"]
        others = {f"ECU{j}" for j in range(1, 7) if j != k} | {"PLANT"}
        assert db.get_message_by_name(layout.state(k)).receivers == others
        assert db.get_message_by_name(layout.sensor(k)).receivers == {f"ECU{k}"}


def test_every_message_is_documented_and_protected() -> None:
    db = load_database(6)
    for m in db.messages:
        attrs = m.dbc.attributes
        assert attrs["E2EDataID"].value == m.frame_id ^ 0x5A00
        assert m.cycle_time == (100 if m.frame_id in (0x10, 0x11) or m.frame_id >= 0x700 else 1)
        # heartbeats are cyclic only while the plant starts the run (docs/interface.md)
        expected = ("CyclicIfActive",) if m.frame_id >= 0x700 else ("Cyclic",
                                                                     "CyclicAndSpontaneous")
        assert m.send_type in expected, m.name
        assert m.comment
        assert m.length == 8
        sig = {s.name: s for s in m.signals}
        assert (sig["CRC"].start, sig["CRC"].length) == (0, 8)
        assert (sig["Counter"].start, sig["Counter"].length, sig["Counter"].maximum) == (8, 4, 14)
        for s in m.signals:
            assert s.byte_order == "little_endian"
            assert s.comment, f"{m.name}.{s.name} has no comment"
            assert s.unit == UNITS.get(s.name), f"{m.name}.{s.name} unit"
            assert s.minimum is not None and s.maximum is not None


def test_signal_details() -> None:
    db = load_database(6)
    sensor = db.get_message_by_name("PLANT_Sensor_1")
    v = sensor.get_signal_by_name("Velocity")
    assert (v.start, v.length, v.is_signed, v.scale, v.unit) == (20, 20, True, 1e-4, "m/s")
    assert (v.minimum, v.maximum) == (-52.4288, 52.4287)
    p = sensor.get_signal_by_name("Position")
    assert (p.start, p.length, p.minimum, p.maximum, p.unit) == (40, 24, -838.8608, 838.8607, "m")
    for name in ("PLANT_Sensor_1", "ECU_State_1"):
        frame = db.get_message_by_name(name)
        c = frame.get_signal_by_name("Cycle")
        assert (c.start, c.length, c.is_signed, c.minimum, c.maximum) == (12, 7, False, 0, 127)
        a = frame.get_signal_by_name("AdhesionLimited")
        assert (a.start, a.length, a.is_signed, a.minimum, a.maximum) == (19, 1, False, 0, 1)
    for name in ("ECU_Command_1", "ECU_Diag_1"):
        c = db.get_message_by_name(name).get_signal_by_name("Cycle")
        assert (c.start, c.length, c.minimum, c.maximum) == (16, 8, 0, 255)
    force = db.get_message_by_name("ECU_Command_1").get_signal_by_name("BrakeForce")
    assert force.is_float and (force.start, force.length) == (32, 32)
    assert (force.minimum, force.maximum, force.unit) == (-1e9, 1e9, "N")
    control = db.get_message_by_name("PLANT_Control")
    assert control.get_signal_by_name("RunState").choices[4] == "ABORTED"
    assert control.get_signal_by_name("Mode").choices[1] == "REALTIME"
    assert control.get_signal_by_name("CyclePeriod").unit == "us"
    diag = db.get_message_by_name("ECU_Diag_1")
    assert diag.get_signal_by_name("DiagIndex").is_multiplexer
    assert {s.name: s.multiplexer_ids for s in diag.signals if s.multiplexer_ids} == {
        "PhiHat": [0], "UConsensus": [1], "UPotential": [2], "UDisturbance": [3]
    }
    info = db.get_message_by_name("PLANT_RunInfo")
    page = info.get_signal_by_name("InfoPage")
    assert page.is_multiplexer and (page.start, page.length, page.is_signed) == (12, 4, False)
    assert (page.minimum, page.maximum) == (0, 7)
    assert dict(page.choices) == {int(p): p.name for p in layout.InfoPage}
    assert [page.choices[i] for i in range(8)] == [
        "CURVE_V0", "CURVE_DECEL", "BAND_LOW", "BAND_HIGH", "GAP", "MASS", "STIFFNESS",
        "HARDENING",
    ]
    index = info.get_signal_by_name("Index")
    assert (index.start, index.length, index.is_signed, index.minimum, index.maximum) == (
        16, 8, False, 0, 255)
    assert index.multiplexer_ids is None  # present on every page
    assert {s.name: s.multiplexer_ids for s in info.signals if s.multiplexer_ids} == {
        name: [p] for p, name in RUN_INFO_PAGES.items()
    }
    for p, name in RUN_INFO_PAGES.items():
        s = info.get_signal_by_name(name)
        assert s.is_float and (s.start, s.length) == (32, 32)
        assert (s.minimum, s.maximum, s.multiplexer_signal) == (-1e9, 1e9, "InfoPage")
        assert layout.INFO_SIGNALS[layout.InfoPage(p)][:2] == (name, UNITS[name])


def _random_values(message: cantools.database.can.Message, rng: random.Random,
                   page: int | None) -> dict[str, float]:
    values: dict[str, float] = {}
    for s in message.signals:
        if s.multiplexer_ids is not None and page not in s.multiplexer_ids:
            continue
        if s.is_multiplexer:
            values[s.name] = page
        elif s.is_float:
            values[s.name] = rng.uniform(s.minimum, s.maximum)
        elif s.scale == 1:
            values[s.name] = rng.randint(int(s.minimum), int(s.maximum))
        else:
            values[s.name] = rng.uniform(s.minimum, s.maximum)
    return values


def test_cantools_strict_encode_decode_accepts_every_message() -> None:
    db = load_database(6)
    rng = random.Random(1)
    checked = []
    for m in db.messages:
        muxes = [node for node in m.signal_tree if isinstance(node, dict)]
        assert len(muxes) <= 1 and all(len(mux) == 1 for mux in muxes), m.name
        pages = sorted(next(iter(muxes[0].values()))) if muxes else [None]
        for page in pages:
            for _ in range(5):
                values = _random_values(m, rng, page)
                data = m.encode(values, strict=True)
                decoded = m.decode(data, decode_choices=False)
                assert set(decoded) == set(values)
        checked.append((m.name, len(pages)))
    assert ("ECU_Diag_1", 4) in checked and ("PLANT_RunInfo", 8) in checked


@pytest.mark.parametrize("page", list(layout.InfoPage))
def test_cantools_round_trips_every_info_page(page: layout.InfoPage) -> None:
    message = load_database(6).get_message_by_name("PLANT_RunInfo")
    signal = RUN_INFO_PAGES[int(page)]
    value = float(np.float32(1234.5678))
    values = {"CRC": 0x5A, "Counter": 3, "InfoPage": int(page), "Index": 5, signal: value}
    data = message.encode(values, strict=True)
    assert (data[1] >> 4, data[2]) == (int(page), 5)  # InfoPage B1[7:4], Index B2
    assert message.decode(data, decode_choices=False) == values
    assert message.decode(data)["InfoPage"] == page.name
    others = [name for name in RUN_INFO_PAGES.values() if name != signal]
    with pytest.raises(cantools.database.EncodeError):
        message.encode({**values, others[0]: value}, strict=True)


@pytest.mark.parametrize("bad", [8, 15])
def test_cantools_rejects_info_page_beyond_7(bad: int) -> None:
    message = load_database(6).get_message_by_name("PLANT_RunInfo")
    with pytest.raises(cantools.database.EncodeError, match="InfoPage"):
        message.encode({"CRC": 0, "Counter": 0, "InfoPage": bad, "Index": 0, "CurveV0": 1.0},
                       strict=True)
    with pytest.raises(cantools.database.DecodeError):
        message.decode(bytes([0, bad << 4, 0, 0, 0, 0, 0x80, 0x3F]))


def test_load_from_path(tmp_path: Path) -> None:
    db = load_database(path=COMMITTED)
    assert carriages_of(db) == 6
    assert load_database(6, path=COMMITTED).messages[0].name == "PLANT_Control"
    with pytest.raises(DbcError, match="describes 6 carriages, not 4"):
        load_database(4, path=COMMITTED)


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ 1 X: 8 Y\n SG_ A : 0|80@1+ (1,0) [0|1] \"\" Z\n")
    with pytest.raises(DbcError, match=r"broken\.dbc"):
        load_database(path=broken)
    with pytest.raises(DbcError, match=r"missing\.dbc"):
        load_database(path=tmp_path / "missing.dbc")


def test_cli_writes_file(tmp_path: Path) -> None:
    out = tmp_path / "t.dbc"
    assert main(["--carriages", "3", "-o", str(out)]) == 0
    assert out.read_text() == generate_dbc(3)
    with pytest.raises(SystemExit):
        main(["--carriages", "65", "-o", str(out)])


def test_family_blocks_fit_the_largest_train_in_priority_order() -> None:
    """Any n up to MAX_CARRIAGES fits: no family's block runs into the next one."""
    n = layout.MAX_CARRIAGES
    sensors = {layout.sensor_id(k) for k in range(1, n + 1)}
    states = {layout.state_id(k) for k in range(1, n + 1)}
    commands = {layout.command_id(k) for k in range(1, n + 1)}
    assert max(sensors) < min(states) and max(states) < min(commands)
    assert max(commands) < layout.DIAG_BASE
    for k in range(1, n + 1):
        for frame_id in (layout.sensor_id(k), layout.state_id(k), layout.command_id(k),
                         layout.diag_id(k), layout.status_id(k)):
            assert layout.carriage_of(frame_id) == k
    with pytest.raises(ValueError, match="no carriage"):
        layout.carriage_of(layout.CONTROL_ID)


# -- the standard attributes other tools look for -------------------------------------------
#: GenSigStartValue where 0 is not the right raw start value (docs/interface.md).
NONZERO_START = {"Carriages": "n", "CyclePeriod": 1000, "ProtocolVersion": 2, "Carriage": "k"}


@pytest.mark.parametrize("n", [2, 6, 64])
def test_cantools_sees_baudrate_bustype_frame_format_and_start_values(n: int) -> None:
    db = load_database(n)
    assert [bus.baudrate for bus in db.buses] == [layout.DEFAULT_BITRATE]
    attributes = db.dbc.attributes
    assert attributes["BusType"].value == "CAN" and attributes["Baudrate"].value == 500_000
    assert attributes["E2EProfile"].value == "PROFILE_01"
    assert attributes["E2EDataIDMode"].value == "BOTH"
    for message in db.messages:
        assert not message.is_fd
        frame_format = message.dbc.attributes["VFrameFormat"]
        assert frame_format.definition.choices[int(frame_format.value)] == "StandardCAN"
        assert "E2EDataID" in message.dbc.attributes
        for signal in message.signals:
            want = NONZERO_START.get(signal.name, 0)
            if want == "n":
                want = n
            elif want == "k":
                want = layout.carriage_of(message.frame_id)
            assert signal.raw_initial == want, (message.name, signal.name)
            lo = (signal.minimum - signal.offset) / signal.scale
            hi = (signal.maximum - signal.offset) / signal.scale
            assert lo <= signal.raw_initial <= hi, (message.name, signal.name)


def test_canmatrix_reads_the_attributes_of_the_committed_dbc() -> None:
    formats = pytest.importorskip("canmatrix.formats")
    matrix = formats.loadp_flat(str(COMMITTED))
    assert matrix.attributes["BusType"] == "CAN"
    assert int(matrix.attributes["Baudrate"]) == 500_000
    assert matrix.attributes["E2EProfile"] == "PROFILE_01"
    assert len(matrix.frames) == 2 + 5 * 6
    for frame in matrix.frames:
        assert frame.attribute("VFrameFormat", matrix) == "StandardCAN"
        assert not frame.is_fd and not frame.arbitration_id.extended
        assert frame.attribute("E2EDataID", matrix) is not None
        for signal in frame.signals:
            assert "GenSigStartValue" in signal.attributes
    status = matrix.frame_by_name("ECU_Status_4")
    assert float(status.signal_by_name("Carriage").attributes["GenSigStartValue"]) == 4
    assert float(status.signal_by_name("NodeState").attributes["GenSigStartValue"]) == 0


def test_bitrate_goes_into_the_dbc() -> None:
    assert load_database(2).buses[0].baudrate == 500_000
    text = generate_dbc(2, bitrate=250_000)
    assert 'BA_ "Baudrate" 250000;' in text
    assert main(["--carriages", "2", "--bitrate", "125000"]) == 0
    for bad in (0, 2_000_000):
        with pytest.raises(DbcError, match="bitrate"):
            generate_dbc(2, bitrate=bad)


def test_a_frame_of_start_values_fails_its_e2e_check() -> None:
    """docs/interface.md: only ECU_State_44's start values happen to carry a good CRC."""
    from bus.e2e import e2e_crc

    db = load_database(64)
    passing = []
    for message in db.messages:
        page = {s.name: s.raw_initial * s.scale + s.offset for s in message.signals
                if not s.multiplexer_ids or 0 in s.multiplexer_ids}
        data = message.encode(page, strict=False)
        if e2e_crc(message.dbc.attributes["E2EDataID"].value, data) == data[0]:
            passing.append(message.name)
    assert passing == ["ECU_State_44"]


def test_the_runaway_detector_knows_the_velocity_range_of_the_frames():
    """bus.layout.SPEED_MAX is the DBC's Velocity maximum, and the runaway speed never
    exceeds it: a bus run would otherwise stop on the frame, not on the runaway."""
    from bus.dbcgen import build_database
    from hil.harness.reference import run_reference
    from hil.harness.runaway import runaway_speed
    from hil.scenario import load_scenario, load_text

    db = build_database(6)
    for name in ("PLANT_Sensor_1", "ECU_State_3"):
        velocity = db.get_message_by_name(name).get_signal_by_name("Velocity")
        assert velocity.maximum == layout.SPEED_MAX and velocity.minimum < -layout.SPEED_MAX
    case1 = load_scenario("case1")  # 90 km/h: 2 x 25 + 10 m/s = 60 > 52.4
    assert runaway_speed(case1) == layout.SPEED_MAX
    # a train beyond what a frame carries runs on the reference, with the physical bound
    fast = load_text(case1.text.replace("v0_kmh = 90.0", "v0_kmh = 200.0")
                     .replace("v0_kmh = [88, 93, 87, 89, 92, 95.5]",
                              "v0_kmh = [198, 203, 197, 199, 202, 205.5]"), source="fast")
    assert max(fast.v0) > layout.SPEED_MAX
    assert runaway_speed(fast) == 2 * max(max(fast.v0), fast.curve.v0) + 10
    run_reference(fast.with_end(0.05))  # runs: no runaway at the first step
