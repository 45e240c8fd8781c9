"""The C reference ECU (src/ecu/c) in a carriage's place over real SocketCAN.

The program is built on the host (`make`, into the shared dir, so the guest sees it) and
runs next to vcan0 beside the Python plant and ECUs. Each run is compared with the
all-Python run of the same scenario on the host's embedded bus, signal by signal in LSB:
velocity and position in 1e-4 (their resolution), BrakeForce and the diagnostics as
float32 (units in the last place).

The guest is slow for Python (0.1-0.5 s per cycle with five Python ECUs, 0.05-0.1 s
with the plant alone, and 30-90 s to import hil once), so CI runs cuts: case 1 to 0.1 s,
and case 2 compressed (its skid moved to 0.1 s) to 0.3 s. RAILBRAKE_C_ECU_FULL=1 runs
case 1 to 2 s and case 2 in full (10 s); both were run so and their figures are in
docs/interface.md ("Building an ECU from this ICD").
"""

from __future__ import annotations

import json
import math
import os
import shlex
import struct
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import can
import cantools
import e2e.p01
import numpy as np
import pytest

from bus import layout
from bus.e2e import E2EReceiver, E2EStatus
from ecu import c as c_ecu
from hil.results.trace import Trace
from hil.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "train.dbc"
HIL = [sys.executable, "-m", "hil.cli"]
FULL = os.environ.get("RAILBRAKE_C_ECU_FULL", "").strip() in {"1", "true", "yes"}
CASE1_END = 2.0 if FULL else 0.1
RUN_TIMEOUT = 1800.0 if FULL else 420.0
K = 3
#: pytest-timeout's per-test limit (pyproject: 600 s) would stop a full-length run first
pytestmark = pytest.mark.timeout(2 * RUN_TIMEOUT + 300)


def sh(*args: str | Path) -> str:
    return " ".join(shlex.quote(str(a)) for a in args)


def run_script(vcan_host, workdir: Path, script: str, timeout: float = RUN_TIMEOUT):
    t0 = time.monotonic()
    # matplotlib's font cache would otherwise be rebuilt in every guest process
    env = {"MPLCONFIGDIR": str(workdir.parent / "mplconfig")}
    res = vcan_host.run(["sh", "-c", script], timeout=timeout, cwd=str(workdir), env=env)
    (workdir / "script.stdout").write_text(res.stdout)
    (workdir / "script.stderr").write_text(res.stderr)
    (workdir / "script.seconds").write_text(f"{time.monotonic() - t0:.1f}\n")
    return res


@pytest.fixture(scope="module")
def program(vcan_shared_dir: Path) -> Path:
    """The C ECU, built here from the DBC into the dir the guest shares."""
    build = c_ecu.build(vcan_shared_dir / "c-ecu-build")
    return build / c_ecu.PROGRAM


def python_run(tmp: Path, case: str | Path, end: float | None = None) -> Path:
    """The all-Python run on the host's embedded bus: the reference."""
    out = tmp / "python"
    args = [*HIL, "run", str(case), "--bus", "virtual", "--out", str(out), "--no-figures"]
    if end is not None:
        args += ["--end", str(end)]
    res = subprocess.run(args, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr
    return out


# -- comparing two runs in LSB ------------------------------------------------------------

def _f32_units(a: float, b: float) -> int:
    """Distance of two float32 values in units in the last place."""
    def key(x: float) -> int:
        bits = struct.unpack("<i", struct.pack("<f", x))[0]
        return bits if bits >= 0 else -(bits & 0x7FFFFFFF)
    return abs(key(a) - key(b))


def _frames_by_id(path: Path) -> dict[int, list[bytes]]:
    frames: dict[int, list[bytes]] = defaultdict(list)
    for msg in can.LogReader(str(path)):
        frames[msg.arbitration_id].append(bytes(msg.data))
    return frames


def bus_deviation_lsb(ours: Path, reference: Path) -> dict[str, int]:
    """Largest difference of every cyclic signal on the bus between two captures, in LSB:
    the n-th frame of each ID against the n-th of the same ID (per page for ECU_Diag)."""
    db = cantools.database.load_file(DBC)
    a, b = _frames_by_id(ours), _frames_by_id(reference)
    worst: dict[str, int] = defaultdict(int)
    for frame_id in sorted(set(a) | set(b)):
        name = db.get_message_by_frame_id(frame_id).name
        if not name.startswith(("PLANT_Sensor", "ECU_State", "ECU_Command", "ECU_Diag")):
            continue  # start-up, heartbeats and RunInfo depend on timing, not on the law
        assert len(a[frame_id]) == len(b[frame_id]), name
        for x, y in zip(a[frame_id], b[frame_id], strict=True):
            dx = db.decode_message(frame_id, x, decode_choices=False, scaling=False)
            dy = db.decode_message(frame_id, y, decode_choices=False, scaling=False)
            assert dx.keys() == dy.keys(), name
            for signal, value in dx.items():
                if signal in ("CRC", "Counter"):
                    continue
                other = dy[signal]
                if isinstance(value, float):
                    lsb = _f32_units(value, other)
                else:
                    lsb = abs(int(value) - int(other))
                family = name.rsplit("_", 1)[0]
                worst[f"{family}.{signal}"] = max(worst[f"{family}.{signal}"], lsb)
    return dict(worst)


def trace_deviation(ours: Path, reference: Path, masses) -> dict[str, float]:
    """Largest difference per trace signal (v and x in 1e-4 LSB, forces in float32 units)."""
    t1 = Trace.read_csv(ours, masses)
    t2 = Trace.read_csv(reference, masses)
    assert t1.length == t2.length
    out = {}
    for name in ("v", "x"):
        d = np.abs(getattr(t1, name)[: t1.length] - getattr(t2, name)[: t2.length])
        out[name] = float(np.nanmax(d) / 1e-4)
    for name in ("u", "u1", "u2", "u3", "phi_hat"):
        x, y = getattr(t1, name)[: t1.length].ravel(), getattr(t2, name)[: t2.length].ravel()
        out[name] = float(max((_f32_units(p, q) for p, q in zip(x, y, strict=True)
                               if not (math.isnan(p) and math.isnan(q))), default=0))
    return out


def assert_c_frames_pass_e2e(capture: Path, k: int) -> int:
    """Every frame ECUk sent decodes with cantools (strict ranges) and is E2E-clean: the
    Profile 1 oracle accepts its CRC and the counter runs on by one (INITIAL, then OK)."""
    db = cantools.database.load_file(DBC)
    ids = {layout.state_id(k), layout.command_id(k), layout.diag_id(k), layout.status_id(k)}
    receivers: dict[int, E2EReceiver] = {}
    count = 0
    for msg in can.LogReader(str(capture)):
        if msg.arbitration_id not in ids:
            continue
        message = db.get_message_by_frame_id(msg.arbitration_id)
        data = bytes(msg.data)
        values = message.decode(data, decode_choices=False)
        for signal in message.signals:  # cantools' decode does not check ranges: we do
            if signal.name in values and signal.minimum is not None:
                assert signal.minimum <= values[signal.name] <= signal.maximum, signal.name
        data_id = int(message.dbc.attributes["E2EDataID"].value)
        assert e2e.p01.e2e_p01_check(bytearray(data), data_id), (message.name, data.hex())
        receiver = receivers.setdefault(msg.arbitration_id, E2EReceiver(data_id))
        status = receiver.check(data)
        assert status in (E2EStatus.INITIAL, E2EStatus.OK), (message.name, status)
        count += 1
    return count


# -- the tests ---------------------------------------------------------------------------

def test_c_ecu_as_carriage_3_equals_the_all_python_run(vcan_host, vcan_workdir: Path,
                                                       program: Path, tmp_path: Path) -> None:
    """`hil run case1 --bus socketcan:vcan0 --external-ecu 3` with the C program taking
    carriage 3, in lockstep: the bus and the trace are the all-Python run's, to the LSB."""
    scenario = load_scenario("case1")
    config = vcan_workdir / "ecu3.conf"
    config.write_text(c_ecu.config_text(scenario.build_controller(K - 1), K))
    out = vcan_workdir / "run"
    script = f"""
        {sh(*HIL, "run", "case1", "--end", CASE1_END, "--bus", "socketcan:vcan0",
            "--external-ecu", K, "--out", out, "--no-figures")} > hil.out 2> hil.err &
        HIL=$!
        {sh(program, K, "--bus", "vcan0", "--config", config, "--stats", "ecu3.json")} \
            2> ecu.err
        ECU=$?
        wait $HIL
        echo "hil=$? ecu=$ECU"
    """
    res = run_script(vcan_host, vcan_workdir, script)
    assert "hil=0 ecu=0" in res.stdout, ((vcan_workdir / "hil.err").read_text(),
                                        (vcan_workdir / "ecu.err").read_text())
    reference = python_run(tmp_path, "case1", CASE1_END)
    cycles = round(CASE1_END / scenario.dt)

    stats = json.loads((vcan_workdir / "ecu3.json").read_text())
    assert stats["cycles_computed"] == cycles and stats["cycles_degraded"] == 0
    assert not any(stats[key] for key in ("wrong_crc", "repeated", "stale", "decode_errors"))

    lsb = bus_deviation_lsb(out / "capture.log", reference / "capture.log")
    trace = trace_deviation(out / "trace.csv", reference / "trace.csv", scenario.params.masses)
    (vcan_workdir / "deviation.json").write_text(json.dumps({"bus_lsb": lsb, "trace": trace},
                                                            indent=1))
    print(f"\ncase1 {CASE1_END} s, C ECU3: max deviation in LSB on the bus {lsb}, "
          f"in the trace {trace}")
    assert {"PLANT_Sensor.Velocity", "PLANT_Sensor.Position", "ECU_Command.BrakeForce",
            "ECU_Diag.PhiHat"} <= lsb.keys()
    assert max(lsb.values()) <= 1, lsb
    assert max(trace.values()) <= 1, trace
    assert assert_c_frames_pass_e2e(out / "capture.log", K) >= 6 * cycles + 2  # + heartbeats


def _case2_cut(workdir: Path) -> tuple[Path, float]:
    """Case 2 with its adhesion loss moved from 3.5 s to 0.1 s for 0.1 s, to 0.3 s."""
    text = (REPO / "src" / "hil" / "scenario" / "builtin" / "case2.toml").read_text()
    text = text.replace('name = "case2"', 'name = "case2-cut"')
    text = text.replace("start = 3.5", "start = 0.1").replace("duration = 1.0",
                                                                "duration = 0.1")
    text = text.replace("end = 10.0 ", "end = 0.3  ")
    path = workdir / "case2-cut.toml"
    path.write_text(text)
    return path, 0.3


def _metrics_deviation(ours: dict, reference: dict, dt: float) -> list[str]:
    """Metrics that differ by more than the ICD's quantisation (docs/interface.md):
    1e-4 m/s (0.00036 km/h) for speeds, 1e-4 m for lengths, one cycle for times, and
    float32 rounding (2^-23 relative) for forces and accelerations."""
    problems = []

    def visit(key: str, a, b) -> None:
        if isinstance(a, dict):
            for sub in a:
                if sub not in ("extra", "harness"):
                    visit(f"{key}.{sub}", a[sub], b[sub])
        elif isinstance(a, list):
            assert len(a) == len(b), key
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                visit(f"{key}[{i}]", x, y)
        elif isinstance(a, float) and isinstance(b, float):
            if "kmh" in key:
                tolerance = 0.00036
            elif "time" in key or key.endswith("_s") or "_s[" in key:
                tolerance = dt
            elif "newton" in key or "mps2" in key:
                tolerance = 2.0 ** -23 * max(abs(a), abs(b)) + 1e-9
            else:
                tolerance = 1e-4
            if abs(a - b) > tolerance:
                problems.append(f"{key}: {a} vs {b}")
        elif a != b:
            problems.append(f"{key}: {a!r} vs {b!r}")

    visit("metrics", ours, reference)
    return problems


def test_six_c_ecus_run_case2_with_the_python_metrics(vcan_host, vcan_workdir: Path,
                                                      program: Path, tmp_path: Path) -> None:
    """`hil run ... --c-ecu all` over vcan0: every carriage's ECU is the C program."""
    if FULL:
        case, end = "case2", 10.0
    else:
        path, end = _case2_cut(vcan_workdir)
        case = str(path)
    out = vcan_workdir / "run"
    res = run_script(vcan_host, vcan_workdir, sh(
        *HIL, "run", case, "--bus", "socketcan:vcan0", "--c-ecu", "all", "--c-ecu-program",
        program, "--out", out, "--no-figures"))
    assert res.returncode == 0, f"{res.stdout}\n{res.stderr}"
    launch = json.loads((out / "launch.json").read_text())
    assert launch["status"] == "ok"
    cycles = round(end / 0.001)
    for k in range(1, 7):
        stats = json.loads((out / f"c-ecu{k}.json").read_text())
        assert stats["exit_code"] == 0 and stats["cycles_computed"] == cycles, stats
        assert not any(stats[key] for key in ("wrong_crc", "repeated", "stale",
                                              "decode_errors", "lost")), stats
    reference = python_run(tmp_path, case)
    ours = json.loads((out / "metrics.json").read_text())
    theirs = json.loads((reference / "metrics.json").read_text())
    assert ours["duration"] == pytest.approx(end)
    assert sum(ours["adhesion_limited_s"]) > 0  # the run went through the skid
    problems = _metrics_deviation(ours, theirs, 0.001)
    scenario = load_scenario(case)
    lsb = bus_deviation_lsb(out / "capture.log", reference / "capture.log")
    trace = trace_deviation(out / "trace.csv", reference / "trace.csv", scenario.params.masses)
    (vcan_workdir / "deviation.json").write_text(json.dumps(
        {"bus_lsb": lsb, "trace": trace, "metrics": problems}, indent=1))
    print(f"\n{case} to {end} s, six C ECUs: max deviation in LSB on the bus {lsb}, "
          f"in the trace {trace}; metrics beyond the quantisation: {problems or 'none'}")
    assert not problems
    assert max(lsb.values()) <= 1 and max(trace.values()) <= 1
    for k in range(1, 7):
        assert assert_c_frames_pass_e2e(out / "capture.log", k) >= 6 * cycles + 2


PLANT_SCRIPT = r'''
"""A scripted plant for carriage 3 in REALTIME, with faults on the neighbours' frames."""
import json, subprocess, sys, time
import can
from bus import layout
from bus.codec import Codec
from hil.scenario import load_scenario

program, config, out = sys.argv[1:4]
K, PERIOD_US, CYCLES = 3, 20000, 45
CORRUPT, LOST, REPEAT = 10, 20, 25       # ECU_State_2 corrupted, _4 lost, _5 sent twice
LOST5 = range(30, 35)                    # ECU_State_6 lost for 5 cycles
bus = can.Bus(interface="socketcan", channel="vcan0",
              can_filters=[{"can_id": i, "can_mask": 0x7FF}
                           for i in (layout.state_id(K), layout.command_id(K),
                                     layout.diag_id(K), layout.status_id(K))])
codec = Codec.for_carriages(6)
ecu = subprocess.Popen([program, str(K), "--bus", "vcan0", "--config", config,
                        "--stats", out + "/ecu3.json"], stderr=open(out + "/ecu.err", "w"))
received = []
sent = []  # the cycles' frames as they went on the bus, for the host's Python replay

def send(name, values):
    data = codec.encode(name, values)
    bus.send(can.Message(arbitration_id=codec.frame_id(name), is_extended_id=False,
                         data=data))
    return data

def control(state, cycle=0):
    send(layout.CONTROL, {"RunState": state, "Carriages": 6, "CyclePeriod": PERIOD_US,
                          "Mode": 1, "Cycle": cycle})
    for page, index, value in load_scenario("case1").run_info():
        send(layout.RUN_INFO, {"InfoPage": int(page), "Index": index,
                               layout.INFO_SIGNALS[page][0]: value})

def collect(until, want=None):
    while time.monotonic() < until:
        msg = bus.recv(max(until - time.monotonic(), 0.0))
        if msg is None:
            return False
        received.append((msg.arbitration_id, bytes(msg.data).hex()))
        if want is not None and want(msg):
            return True
    return False

def is_status(state):
    return lambda m: (m.arbitration_id == layout.status_id(K)
                      and (m.data[1] >> 4) == state)

time.sleep(0.3)
ready = False
for _ in range(50):                                    # STARTING every 100 ms
    control(1)
    if collect(time.monotonic() + 0.1, is_status(1)):
        ready = True
        break
control(2)                                             # RUNNING, cycle 0
collect(time.monotonic() + 1.0, is_status(2))
v, x = [25.0, 25.1, 24.9, 25.05, 24.95, 25.0], [-10.0 * (i + 1) for i in range(6)]
for cycle in range(CYCLES):
    for i in range(6):
        x[i] += v[i] * PERIOD_US * 1e-6
    for j in (1, 2, 4, 5, 6):
        values = {"Cycle": cycle % 128, "AdhesionLimited": 0,
                  "Velocity": round(v[j - 1], 4), "Position": round(x[j - 1], 4)}
        data = bytearray(codec.encode(layout.state(j), values))
        if (j == 4 and cycle == LOST) or (j == 6 and cycle in LOST5):
            continue                                   # sent by the ECU, lost on the way
        if j == 2 and cycle == CORRUPT:
            data[3] ^= 0x10
        frame = can.Message(arbitration_id=layout.state_id(j), is_extended_id=False,
                            data=bytes(data))
        for _ in range(2 if j == 5 and cycle == REPEAT else 1):
            bus.send(frame)
            sent.append((cycle, layout.state_id(j), bytes(data).hex()))
    data = send(layout.sensor(K), {"Cycle": cycle % 128, "AdhesionLimited": 0,
                                   "Velocity": round(v[K - 1], 4),
                                   "Position": round(x[K - 1], 4)})
    sent.append((cycle, layout.sensor_id(K), data.hex()))
    collect(time.monotonic() + 1.0, lambda m: m.arbitration_id == layout.command_id(K)
            and m.data[2] == cycle % 256)
collect(time.monotonic() + 0.3)
control(3, CYCLES)                                     # STOPPED
code = ecu.wait(timeout=10)
json.dump({"ready": ready, "exit": code, "frames": received, "sent": sent},
          open(out + "/plant.json", "w"))
bus.shutdown()
'''


def python_replay(sent: list, dt: float) -> list[tuple[int, str]]:
    """What `ecu.node.EcuNode` (REALTIME, the C ECU's configuration) sends for the cycles'
    frames the scripted plant sent: its state, command and diagnostics frames, in order.
    Each cycle: the frames, then 0.6 T (past the 0.5 T deadline), then the rest."""
    from bus.codec import Codec
    from bus.layout import Mode, RunState
    from ecu.controller import ConsensusBrakeController
    from ecu.node import EcuNode

    codec = Codec.for_carriages(6)
    out: list[tuple[int, str]] = []
    subscribers: dict[int, list] = {}

    class Net:  # what EcuNode needs of a Network
        def __init__(self) -> None:
            self.codec = codec.clone()

        def subscribe(self, frame_id, callback, *, port=None, on_error=None) -> None:
            subscribers.setdefault(frame_id, []).append((callback, port, on_error))

        def send(self, name, values) -> None:
            out.append((self.codec.frame_id(name), self.codec.encode(name, values).hex()))

    def deliver(frame_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        for callback, port, on_error in subscribers.get(frame_id, []):
            try:
                decoded = port.decode(data)
            except Exception as error:  # DecodeError, as Network does
                on_error(msg, error)
                continue
            callback(decoded, msg)

    c = load_scenario("case1").build_controller(K - 1)
    controller = ConsensusBrakeController(
        index=c.index, mass=c.mass, dt=dt, curve=c.curve,
        velocity_neighbours=c.velocity_neighbours,
        displacement_offsets=c.displacement_offsets, gains=c.gains, switches=c.switches)
    now = [0.0]
    node = EcuNode(K, 6, dt, controller, Net(), neighbour_timeout=0.5 * dt,
                   clock=lambda: now[0], plausible_accel=1e12)
    plant = codec.clone()
    for state in (RunState.STARTING, RunState.RUNNING):
        deliver(layout.CONTROL_ID, plant.encode(layout.CONTROL, {
            "RunState": int(state), "Carriages": 6, "CyclePeriod": round(dt * 1e6),
            "Mode": int(Mode.REALTIME), "Cycle": 0}))
    cycles = sorted({cycle for cycle, _, _ in sent})
    for cycle in cycles:
        for _, frame_id, data in (f for f in sent if f[0] == cycle):
            deliver(frame_id, bytes.fromhex(data))
        now[0] += 0.6 * dt
        if node.deadline is not None and now[0] >= node.deadline:
            node.on_deadline()
        now[0] += 0.4 * dt
    cyclic = {layout.state_id(K), layout.command_id(K), layout.diag_id(K)}
    return [(i, d) for i, d in out if i in cyclic]


def test_c_ecu_answers_neighbour_faults_over_socketcan(vcan_host, vcan_workdir: Path,
                                                       program: Path) -> None:
    """REALTIME: a corrupted ECU_State_2 is rejected and counted (no NONEWDATA: it came),
    a lost ECU_State_4 is a NONEWDATA check, and both cycles are computed after 0.5 T with
    the neighbour extrapolated and sent with Status DEGRADED; a repeated ECU_State_5 is
    dropped as REPEATED; the frames after the gaps are OKSOMELOST (one lost). ECU_State_6
    lost for 5 cycles: 3 extrapolated, then dropped, and refused for 3 more after it is
    back (its E2E_SM is INVALID). Every state, command and diagnostics frame the program
    sent is the one `ecu.node.EcuNode` sends for the same frames."""
    scenario = load_scenario("case1")
    text = c_ecu.config_text(scenario.build_controller(K - 1), K)
    text = text.replace("cycle_period_us = 1000", "cycle_period_us = 20000")
    text = text.replace("dt = 0.001", "dt = 0.02")
    config = vcan_workdir / "ecu3.conf"
    config.write_text(text)
    script = vcan_workdir / "scripted_plant.py"  # not plant.py: that would shadow `plant`
    script.write_text(PLANT_SCRIPT)
    res = run_script(vcan_host, vcan_workdir, sh(sys.executable, script, program, config,
                                                 vcan_workdir), timeout=300)
    assert res.returncode == 0, f"{res.stdout}\n{res.stderr}"
    result = json.loads((vcan_workdir / "plant.json").read_text())
    assert result["ready"] and result["exit"] == 0, (vcan_workdir / "ecu.err").read_text()
    db = cantools.database.load_file(DBC)
    commands = [db.decode_message(i, bytes.fromhex(d), decode_choices=False)
                for i, d in result["frames"] if i == layout.command_id(K)]
    assert [c["Cycle"] for c in commands] == list(range(45))
    degraded = [c["Cycle"] for c in commands if c["Status"] == 1]
    assert degraded == [10, 20, *range(30, 38)], degraded
    stats = json.loads((vcan_workdir / "ecu3.json").read_text())
    assert stats["wrong_crc"] == {"0x141": 1}
    assert stats["repeated"] == {"0x144": 1}
    assert stats["no_new_data"] == {"0x143": 1, "0x145": 5}
    # the frame after each gap: counters skipped, within the window the NONEWDATA checks
    # (for ECU_State_2, the WRONGCRC check) opened: OKSOMELOST; ECU_State_6's is refused
    assert stats["some_lost"] == {"0x141": 1, "0x143": 1}
    assert stats["lost"] == {"0x141": 1, "0x143": 1, "0x145": 5}
    assert stats["sm_invalid"] == {"0x145": 3}
    assert stats["cycles_degraded"] == 10 and stats["cycles_computed"] == 45
    assert stats["neighbour_drops"] == 1
    assert stats["e2e_sm"]["0x141"] == "VALID"  # one error in six is tolerated
    assert stats["e2e_sm"]["0x145"] == "VALID"  # back after 4 clean frames
    cyclic = {layout.state_id(K), layout.command_id(K), layout.diag_id(K)}
    ours = [(i, d) for i, d in result["frames"] if i in cyclic]
    assert ours == python_replay(result["sent"], 0.02)
    capture = vcan_workdir / "ecu3.log"
    with can.Logger(str(capture)) as log:
        for frame_id, data in result["frames"]:
            log.on_message_received(can.Message(arbitration_id=frame_id, is_extended_id=False,
                                                data=bytes.fromhex(data)))
    assert assert_c_frames_pass_e2e(capture, K) == len(result["frames"])
