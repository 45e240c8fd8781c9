"""The bulk decoding pass (`hil.analysis.bulk`) gives what the per-frame pass gives.

Same E2E verdict, lost count, page and kind of every frame, the same records, controls,
heartbeats and run parameters, and so the same analysis.json, metrics.json and trace.csv
to the byte, on hand-made captures damaged in every way the decoder distinguishes: CRC
failures, counter 15, repeated, skipped and replayed frames, wrong DLCs, values out of
range, unknown multiplexer pages, remote/FD/extended frames, frames out of order. The
same on a real run with the fault injector: tests/integration/test_analyze_bulk_faults.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_analyze import SyntheticRun

from bus import layout
from bus.codec import Codec
from bus.e2e import E2EReceiver, P01Config, crc_of_payload, data_id_state
from hil.analysis.bulk import crc_ok, decode_frames_bulk, e2e_check
from hil.analysis.pipeline import _database, analyze, write_outputs
from hil.analysis.reader import read_capture
from hil.analysis.rebuild import Decoded, decode_frames

RECORDS = ("sensors", "states", "commands", "diags")
PER_FRAME = ("status", "lost", "page", "kind")
OTHER = ("decode_errors", "controls", "run_info", "run_info_changes", "statuses",
         "origin_known", "runs_started", "cycle_offset")


def assert_same_decoded(a: Decoded, b: Decoded) -> None:
    for name in PER_FRAME:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y), (name, np.flatnonzero(x != y)[:10])
    for name in RECORDS:
        y = getattr(b, name)
        x = np.array(getattr(a, name), dtype=np.float64).reshape(-1, y.shape[1])
        assert x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=True), name
        assert np.array_equal(np.signbit(x), np.signbit(y)), name  # -0.0 stays -0.0
    for name in OTHER:
        # repr: the same values of the same types (an int stays an int)
        assert repr(getattr(a, name)) == repr(getattr(b, name)), name


def assert_same_analysis(path: Path, out: Path) -> None:
    """Per-frame and bulk: the same decoding pass, and byte-equal output files."""
    frames = read_capture(path)
    db, n, _ = _database(frames, None, [])
    assert_same_decoded(decode_frames(frames, Codec(db), n),
                        decode_frames_bulk(frames, Codec(db), n))
    written = {}
    for per_frame in (True, False):
        analysis = analyze(path, per_frame=per_frame)
        where = out / ("per-frame" if per_frame else "bulk")
        write_outputs(analysis, where, figures=False)
        written[per_frame] = {p.name: p.read_bytes() for p in sorted(where.iterdir())}
    assert written[True].keys() == written[False].keys()
    for name, content in written[True].items():
        assert content == written[False][name], name


def _parts(line: str) -> tuple[str, str, str, str]:
    stamp, channel, frame = line.split()[:3]
    ident, _, data = frame.partition("#")
    return stamp, channel, ident, data


def _with_data(line: str, data: bytes) -> str:
    stamp, channel, ident, _ = _parts(line)
    return f"{stamp} {channel} {ident}#{data.hex().upper()}"


def _reprotect(line: str, codec: Codec, data: bytearray) -> str:
    """The frame with `data`, its CRC made valid again (a faulty gateway)."""
    frame_id = int(_parts(line)[2], 16)
    x = int.from_bytes(data, "little") & ~0xFF
    crc = crc_of_payload(data_id_state(codec.message(frame_id).data_id), x)
    return _with_data(line, (x | crc).to_bytes(8, "little"))


def damage(lines: list[str], codec: Codec, rng: np.random.Generator) -> list[str]:
    """Every kind of damage, at random places."""
    out: list[str] = []
    for line in lines:
        r = rng.random()
        data = bytearray(bytes.fromhex(_parts(line)[3]))
        if r < 0.04:
            continue  # dropped
        if r < 0.07:
            out += [line] * int(rng.integers(2, 4))  # repeated
            continue
        if r < 0.10 and data:
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))  # CRC fails
            out.append(_with_data(line, bytes(data)))
            continue
        if r < 0.12 and len(data) == 8:
            data[1] = (data[1] & 0xF0) | 0x0F  # counter 15: invalid whatever the CRC
            out.append(_reprotect(line, codec, data))
            continue
        if r < 0.14 and len(data) == 8:
            data[4:8] = b"\xff\xff\xff\x7f"  # a NaN or far out of range, good CRC
            out.append(_reprotect(line, codec, data))
            continue
        if r < 0.15 and len(data) == 8:
            data[1] = (data[1] & 0x0F) | 0xF0  # a multiplexer page that does not exist
            out.append(_reprotect(line, codec, data))
            continue
        if r < 0.16:
            out.append(_with_data(line, bytes(data[:5])))  # wrong DLC
            continue
        if r < 0.17 and out:
            out.append(out[int(rng.integers(max(len(out) - 40, 0), len(out)))])  # replayed
        if r < 0.18 and out:
            out.insert(len(out) - 1, line)  # out of order
            continue
        out.append(line)
    extra = ["(1000.100000) vcan0 100#R", "(1000.100001) vcan0 00000100#0011223344556677",
             "(1000.100002) vcan0 101##1" + "00" * 8, "(1000.100003) vcan0 7FF#00",
             "(1000.100004) vcan0 101##1" + "00" * 24]
    for text in extra:
        out.insert(int(rng.integers(len(out) + 1)), text)
    return out


@pytest.mark.parametrize("seed", range(12))
def test_bulk_equals_per_frame_on_damaged_captures(tmp_path: Path, seed: int) -> None:
    run = SyntheticRun(cycles=60, limited={5: {2}, 6: {1, 2}, 40: {1}})
    lines = damage(run.build(), run.codec, np.random.default_rng(seed))
    path = tmp_path / "damaged.log"
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    assert_same_analysis(path, tmp_path)


def test_bulk_equals_per_frame_on_a_clean_capture(tmp_path: Path) -> None:
    path = SyntheticRun(limited={5: {2}}).write(tmp_path / "clean.log")
    assert_same_analysis(path, tmp_path)


def test_bulk_equals_per_frame_without_running_control(tmp_path: Path) -> None:
    lines = [line for line in SyntheticRun(cycles=200).build()
             if not line.split()[2].startswith(f"{layout.CONTROL_ID:03X}#")]
    path = tmp_path / "no-control.log"
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    assert_same_analysis(path, tmp_path)


def test_bulk_crc_is_the_profile_1_crc() -> None:
    rng = np.random.default_rng(1)
    x = rng.integers(0, 2**63, size=2000, dtype=np.uint64) * np.uint64(2) \
        + rng.integers(0, 2, size=2000, dtype=np.uint64)
    data_id = 0x1234
    state = data_id_state(data_id)
    crc = np.array([crc_of_payload(state, v) for v in x.tolist()], dtype=np.uint64)
    protected = (x & ~np.uint64(0xFF)) | crc
    assert crc_ok(protected, np.full(len(x), state)).all()
    assert not crc_ok(protected ^ np.uint64(1 << 40), np.full(len(x), state)).any()


@pytest.mark.parametrize("config", [P01Config(), P01Config(max_delta_counter_init=2),
                                    P01Config(max_no_new_or_repeated_data=0,
                                              sync_counter_init=3)])
def test_e2e_check_equals_the_receiver_frame_by_frame(config: P01Config) -> None:
    """Random counter steps and CRC failures: every verdict and lost count as the
    receiver's own, and the receiver left in the same state."""
    rng = np.random.default_rng(7)
    data_id = 0x0321
    state = data_id_state(data_id)
    counter, payloads = 0, []
    for _ in range(5000):
        r = rng.random()
        counter = (counter + (1 if r < 0.8 else int(rng.integers(0, 16)))) % 16
        x = (int(rng.integers(0, 2**48)) << 16) | (counter << 8)
        x |= crc_of_payload(state, x)
        if rng.random() < 0.05:
            x ^= 1 << int(rng.integers(0, 64))
        payloads.append(x)
    reference = E2EReceiver(data_id, config)
    expected = [(int(reference.check_int(x)), reference.lost) for x in payloads]
    mine = E2EReceiver(data_id, config)
    status, lost = e2e_check(np.array(payloads, dtype=np.uint64), data_id, mine)
    assert list(zip(status.tolist(), lost.tolist(), strict=True)) == expected
    fields = ("last", "max_delta_counter", "wait_for_first_data", "lost_data",
              "no_new_or_repeated_data_counter", "sync_counter", "lost")
    assert [getattr(mine, f) for f in fields] == [getattr(reference, f) for f in fields]


def test_records_are_arrays_of_the_same_rows(tmp_path: Path) -> None:
    path = SyntheticRun().write(tmp_path / "run.log")
    frames = read_capture(path)
    db, n, _ = _database(frames, None, [])
    bulk = decode_frames_bulk(frames, Codec(db), n)
    assert isinstance(bulk.sensors, np.ndarray) and bulk.sensors.shape == (2 * 20, 6)
    assert dataclasses.fields(bulk)  # still the dataclass build_trace takes
