"""The C ECU node against the Python one, frame for frame, and its answers to faults.

A scripted plant sends the same frames to the C node (librailbrake_ecu.so) and to
`ecu.node.EcuNode` (through a minimal network with its own codec), at the same simulated
times; every frame either sends back (state, command, diagnostics, heartbeats) must be
the same bytes, also across the faults of docs/interface.md, "Late and missing frames" and
"Safe reactions": a corrupted or repeated neighbour frame is dropped and counted, a
missing one leads, in REALTIME 0.5 T after the sensor frame (and in LOCKSTEP when nothing
more can come), to a command with Status DEGRADED computed with the neighbour
extrapolated for up to 3 cycles and dropped beyond; in LOCKSTEP without that, to no
command until it comes. A configuration that does not fit the plant's announcement is a
FAULT; STOPPED, ABORTED and a silent plant end the node.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import pytest

from bus import layout
from bus.codec import Codec, Decoded
from bus.errors import DecodeError
from bus.layout import CommandStatus, Mode, NodeState, RunState
from ecu import c as c_ecu
from ecu.c import binding
from ecu.node import EcuNode
from hil.scenario import load_scenario

K = 3
N = 6
DT = 0.001


@pytest.fixture(scope="module")
def lib(tmp_path_factory: pytest.TempPathFactory):
    return binding.load(c_ecu.build(tmp_path_factory.getbasetemp() / "c-ecu-build"))


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.for_carriages(N)


class _Network:
    """What EcuNode needs of a Network: subscribe, send; frames in through `deliver`."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.out: list[tuple[int, bytes]] = []
        self._callbacks: dict[int, list[Callable[[Decoded, can.Message], None]]] = {}

    def subscribe(self, frame: int | str, callback, *, port=None, on_error=None) -> None:
        frame_id = self.codec.frame_id(frame) if isinstance(frame, str) else frame
        self._callbacks.setdefault(frame_id, []).append((callback, port, on_error))

    def send(self, name: str, values) -> None:
        self.out.append((self.codec.frame_id(name), self.codec.encode(name, values)))

    def deliver(self, frame_id: int, data: bytes) -> None:
        if frame_id not in self._callbacks:
            return
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        for callback, port, on_error in self._callbacks[frame_id]:  # as Network does
            try:
                decoded = (port.decode(data) if port is not None
                           else self.codec.decode(frame_id, data))
            except DecodeError as error:
                if on_error is not None:
                    on_error(msg, error)
                continue
            callback(decoded, msg)


@dataclass
class Pair:
    """The C node and the Python node of carriage K, fed the same frames."""

    lib: object
    codec: Codec
    mode: Mode = Mode.LOCKSTEP
    config: str | None = None
    python: bool = True
    lockstep_timeout: float = 0.0  # lockstep: compute without a missing neighbour after it
    now: float = 0.0
    c_out: list[tuple[int, bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        scenario = load_scenario("case1")
        controller = scenario.build_controller(K - 1)
        text = self.config if self.config is not None else c_ecu.config_text(
            controller, K, lockstep_neighbour_timeout=self.lockstep_timeout)
        self.c = binding.CNode(self.lib, text, K, self.now)
        self.net = _Network(self.codec.clone())
        timeout = (0.5 * DT if self.mode is Mode.REALTIME
                   else (self.lockstep_timeout or None))
        # the plausibility check off: the synthetic plant's positions do not follow v·T
        self.py = EcuNode(K, N, DT, scenario.build_controller(K - 1), self.net,
                          neighbour_timeout=timeout, clock=lambda: self.now,
                          plausible_accel=1e12)

    def feed(self, frame_id: int, data: bytes) -> None:
        self.c.receive(frame_id, data, self.now)
        self.c_out += self.c.pop_all()
        if self.python:
            self.net.deliver(frame_id, data)

    def advance(self, dt: float) -> None:
        """Let time pass: the deadline (and heartbeats) of both nodes."""
        self.now += dt
        self.c.tick(self.now)
        self.c_out += self.c.pop_all()
        if self.python and self.py.deadline is not None and self.now >= self.py.deadline:
            self.py.on_deadline()

    def idle(self) -> None:
        """Lockstep, nothing more can come (the embedded harness's `on_idle`)."""
        self.c.idle()
        self.c_out += self.c.pop_all()
        if self.python:
            self.py.on_idle()

    def assert_same_frames(self) -> None:
        assert self.python
        assert len(self.c_out) == len(self.net.out)
        for i, (ours, theirs) in enumerate(zip(self.c_out, self.net.out, strict=True)):
            assert ours == theirs, f"frame {i}: C {ours} != Python {theirs}"

    def assert_same_counters(self) -> None:
        """The cycle counters and, per neighbour stream, the E2E verdicts of both nodes
        (the C node counts a frame refused by the Cycle guard as `repeated` if its
        counter repeats, else `stale`; the Python node as REPEATED or stale_cycle)."""
        c, py = self.c, self.py
        assert (c.cycles("computed"), c.cycles("degraded"), c.cycles("skipped"),
                c.cycles("drops")) == (py.cycles_computed, py.cycles_degraded,
                                       py.cycles_skipped, py.drops)
        for j in range(1, N + 1):
            if j == K:
                continue
            fid, counts = layout.state_id(j), self.py._states[j].counts
            assert (c.count(fid, "wrong_crc"), c.count(fid, "no_new_data"),
                    c.count(fid, "some_lost"), c.count(fid, "out_of_sequence"),
                    c.count(fid, "sm_invalid"),
                    c.count(fid, "repeated") + c.count(fid, "stale")) == (
                counts["WRONGCRC"], counts["NONEWDATA"], counts["OKSOMELOST"] + counts["SYNC"],
                counts["out_of_sequence"], counts["sm_invalid"],
                counts["REPEATED"] + counts["stale_cycle"]), j
            assert c.sm_state(fid) == self.py._states[j].sm_state.name, j


class Plant:
    """The frames a plant and the other five ECUs put on the bus, through one codec."""

    def __init__(self, codec: Codec, seed: int = 1, *, moving: bool = False) -> None:
        """`moving`: positions advance by v·T each cycle (else they only jitter)."""
        self.codec = codec.clone()
        self.rng = random.Random(seed)
        self.moving = moving
        self.v = [25.0 + self.rng.uniform(-0.5, 0.5) for _ in range(N)]
        self.x = [-10.0 * (i + 1) for i in range(N)]

    def frame(self, name: str, values) -> tuple[int, bytes]:
        return self.codec.frame_id(name), self.codec.encode(name, values)

    def control(self, state: RunState, *, mode: Mode = Mode.LOCKSTEP, cycle: int = 0,
                period_us: int = 1000, carriages: int = N) -> list[tuple[int, bytes]]:
        frames = [self.frame(layout.CONTROL, {
            "RunState": int(state), "Carriages": carriages, "CyclePeriod": period_us,
            "Mode": int(mode), "Cycle": cycle})]
        scenario = load_scenario("case1")
        for page, index, value in scenario.run_info():
            frames.append(self.frame(layout.RUN_INFO, {
                "InfoPage": int(page), "Index": index, layout.INFO_SIGNALS[page][0]: value}))
        return frames

    def step(self) -> None:
        for i in range(N):
            self.v[i] += self.rng.gauss(0, 0.01)
            self.x[i] += self.rng.gauss(0, 0.002) + (self.v[i] * DT if self.moving else 0.0)

    def kinematics(self, name: str, i: int, cycle: int, limited: int = 0) -> tuple[int, bytes]:
        return self.frame(name, {"Cycle": cycle % 128, "AdhesionLimited": limited,
                                 "Velocity": round(self.v[i], 4),
                                 "Position": round(self.x[i], 4)})

    def sensor(self, cycle: int, limited: int = 0) -> tuple[int, bytes]:
        return self.kinematics(layout.sensor(K), K - 1, cycle, limited)

    def state(self, j: int, cycle: int) -> tuple[int, bytes]:
        return self.kinematics(layout.state(j), j - 1, cycle)


def _start(pair: Pair, plant: Plant, mode: Mode = Mode.LOCKSTEP) -> None:
    for frame in plant.control(RunState.STARTING, mode=mode):
        pair.feed(*frame)
    for frame in plant.control(RunState.RUNNING, mode=mode):
        pair.feed(*frame)
    assert pair.c.state == NodeState.RUNNING


def _cycle(pair: Pair, plant: Plant, cycle: int, *, skip: tuple[int, ...] = (),
           corrupt: tuple[int, ...] = (), limited: int = 0) -> dict[int, tuple[int, bytes]]:
    """One cycle's frames into the pair; returns the skipped ones (to deliver late)."""
    plant.step()
    pair.feed(*plant.sensor(cycle, limited))
    skipped = {}
    for j in range(1, N + 1):
        if j == K:
            continue
        frame_id, data = plant.state(j, cycle)  # sent, so its counter moves on
        if j in skip:
            skipped[j] = (frame_id, data)
            continue  # ... and lost (or late) on the way
        if j in corrupt:
            data = bytes([data[0], data[1], data[2] ^ 0x40, *data[3:]])
        pair.feed(frame_id, data)
    return skipped


def _commands(frames: list[tuple[int, bytes]], codec: Codec) -> list[dict]:
    decoder = codec.clone()
    return [decoder.decode(i, d).values for i, d in frames if i == layout.command_id(K)]


def test_lockstep_every_frame_equals_the_python_node(lib, codec) -> None:
    pair, plant = Pair(lib, codec), Plant(codec)
    _start(pair, plant)
    for cycle in range(300):
        _cycle(pair, plant, cycle, limited=int(40 <= cycle < 60))
    pair.assert_same_frames()
    ids = {frame_id for frame_id, _ in pair.c_out}
    assert ids == {layout.state_id(K), layout.command_id(K), layout.diag_id(K),
                   layout.status_id(K)}
    assert pair.c.cycles("computed") == 300 == pair.py.cycles_computed
    for frame in plant.control(RunState.STOPPED, cycle=300):
        pair.feed(*frame)
    assert pair.c.finished and pair.c.exit_code == 0


def test_realtime_faults_are_answered_as_the_icd_says_and_as_the_python_node_does(
        lib, codec) -> None:
    pair, plant = Pair(lib, codec, Mode.REALTIME), Plant(codec, seed=2)
    _start(pair, plant, Mode.REALTIME)
    corrupt_at, missing_at, repeat_at, late_at = 5, 9, 12, 15
    late = {}
    for cycle in range(20):
        if cycle == repeat_at:  # ECU_State_5 twice, the same bytes
            plant.step()
            pair.feed(*plant.sensor(cycle))
            for j in (1, 2, 4, 5, 6):
                frame = plant.state(j, cycle)
                pair.feed(*frame)
                if j == 5:
                    pair.feed(*frame)
        else:
            late = _cycle(pair, plant, cycle, corrupt=(2,) if cycle == corrupt_at else (),
                          skip=(4,) if cycle == missing_at else
                          (6,) if cycle == late_at else ())
        pair.advance(0.4 * DT)  # before the deadline: nothing happens
        pair.advance(0.2 * DT)  # 0.6 T after the sensor frame: the deadline has passed
        if cycle == late_at:
            pair.feed(*late[6])  # after the computation (for it, missing): used, too late
        pair.advance(0.4 * DT)
    # Every frame of the run, bit for bit: both extrapolate the missing neighbour
    # (x + v·T, docs/interface.md "Safe reactions")
    pair.assert_same_frames()
    pair.assert_same_counters()
    commands = _commands(pair.c_out, codec)
    assert len(commands) == 20
    degraded = [i for i, c in enumerate(commands) if c["Status"] == CommandStatus.DEGRADED]
    assert degraded == [corrupt_at, missing_at, late_at]
    assert pair.c.count(layout.state_id(2), "wrong_crc") == 1
    assert pair.c.count(layout.state_id(5), "repeated") == 1
    # came but refused: not also missing ("What a receiver uses")
    assert pair.c.count(layout.state_id(2), "no_new_data") == 0
    assert pair.c.count(layout.state_id(4), "no_new_data") == 1
    # late: missing at the deadline (NONEWDATA), then in sequence again, used, no gap
    assert pair.c.count(layout.state_id(6), "no_new_data") == 1
    assert pair.c.count(layout.state_id(6), "some_lost") == 0
    assert pair.c.cycles("degraded") == 3 and pair.c.cycles("drops") == 0
    # the frame after the missing one: its counter skipped one, within the NONEWDATA
    # window (for ECU_State_2, the WRONGCRC check's): OKSOMELOST
    assert pair.c.count(layout.state_id(4), "some_lost") == 1
    assert pair.c.count(layout.state_id(4), "lost") == 1
    assert pair.c.count(layout.state_id(2), "some_lost") == 1
    assert pair.c.sm_state(layout.state_id(2)) == "VALID"


def _missing_run(lib, codec, mode: Mode, gap: int, *, idle: bool = False,
                 j: int = 4) -> Pair:
    """24 cycles; neighbour j's state frames of cycles 8 .. 8 + gap - 1 lost. REALTIME:
    the deadline passes every cycle; LOCKSTEP with `idle`: the harness says nothing more
    can come once a cycle's frames are in (the embedded harness's `on_idle`)."""
    pair, plant = Pair(lib, codec, mode), Plant(codec, seed=5, moving=True)
    _start(pair, plant, mode)
    for cycle in range(24):
        _cycle(pair, plant, cycle, skip=(j,) if 8 <= cycle < 8 + gap else ())
        if mode is Mode.REALTIME:
            pair.advance(0.6 * DT)
            pair.advance(0.4 * DT)
        elif idle:
            pair.idle()
    pair.assert_same_frames()
    pair.assert_same_counters()
    return pair


#: Commands DEGRADED for a neighbour missing `gap` cycles from cycle 8, and drops: up to 3
#: cycles extrapolated; then dropped; a stream back after 5 NONEWDATA checks is E2E_SM
#: INVALID and refused for 3 more frames (it needs 4 clean ones), so it stays dropped.
MISSING = {1: ([8], 0), 3: ([8, 9, 10], 0), 5: (list(range(8, 16)), 1)}


@pytest.mark.parametrize("gap", sorted(MISSING))
@pytest.mark.parametrize("mode", ["realtime", "lockstep-idle"])
def test_a_missing_neighbour_is_extrapolated_then_dropped_as_by_the_python_node(
        lib, codec, mode: str, gap: int) -> None:
    pair = _missing_run(lib, codec, Mode.REALTIME if mode == "realtime" else Mode.LOCKSTEP,
                        gap, idle=mode == "lockstep-idle")
    commands = _commands(pair.c_out, codec)
    assert [c["Cycle"] for c in commands] == list(range(24))
    want_degraded, want_drops = MISSING[gap]
    assert [c["Cycle"] for c in commands if c["Status"] == CommandStatus.DEGRADED] == \
        want_degraded
    assert pair.c.cycles("drops") == want_drops == pair.py.drops
    assert pair.c.count(layout.state_id(4), "no_new_data") == gap
    assert pair.c.count(layout.state_id(4), "sm_invalid") == (3 if gap == 5 else 0)
    assert pair.c.sm_state(layout.state_id(4)) == "VALID"


@pytest.mark.parametrize("gap", sorted(MISSING))
def test_lockstep_waits_for_a_missing_neighbour_as_the_python_node(lib, codec,
                                                                  gap: int) -> None:
    """Without idle (an OS-level bus before its timeout) both wait: a neighbour is only
    dropped by a computation, so nothing is computed until its frames come back; the
    cycles between are skipped, and the first frame back is WRONGSEQUENCE (no NONEWDATA
    was checked), used: its counter advanced as much as its Cycle."""
    pair = _missing_run(lib, codec, Mode.LOCKSTEP, gap)
    commands = _commands(pair.c_out, codec)
    assert [c["Cycle"] for c in commands] == [c for c in range(24) if not 8 <= c < 8 + gap]
    assert all(c["Status"] == CommandStatus.OK for c in commands)
    assert pair.c.cycles("skipped") == gap and pair.c.cycles("drops") == 0
    assert pair.c.count(layout.state_id(4), "wrong_sequence") == 1


def test_a_neighbour_never_heard_of_is_dropped_at_the_first_deadline(lib, codec) -> None:
    pair, plant = Pair(lib, codec, Mode.REALTIME), Plant(codec, seed=6, moving=True)
    _start(pair, plant, Mode.REALTIME)
    for cycle in range(10):
        _cycle(pair, plant, cycle, skip=(2,) if cycle < 6 else ())  # the coupled one ahead
        pair.advance(0.6 * DT)
        pair.advance(0.4 * DT)
    pair.assert_same_frames()
    pair.assert_same_counters()
    commands = _commands(pair.c_out, codec)
    assert [c["Status"] for c in commands] == [CommandStatus.DEGRADED] * 6 + \
        [CommandStatus.OK] * 4
    assert pair.c.cycles("drops") == 1  # dropped once, at cycle 0, back with its first frame


def test_lockstep_waits_for_a_missing_neighbour_and_computes_when_it_comes(lib, codec) -> None:
    pair, plant = Pair(lib, codec), Plant(codec, seed=3)
    _start(pair, plant)
    _cycle(pair, plant, 0)
    late = _cycle(pair, plant, 1, skip=(6,))
    pair.advance(5.0)  # no deadline in lockstep: the plant's timeout names the ECU
    assert len(_commands(pair.c_out, codec)) == 1
    pair.feed(*late[6])  # the frame itself, late (a new frame for an old cycle would be
    # out of sequence for the Python node: docs/interface.md, "What a receiver uses")
    commands = _commands(pair.c_out, codec)
    assert [c["Cycle"] for c in commands] == [0, 1]
    assert commands[1]["Status"] == CommandStatus.OK
    pair.assert_same_frames()


def test_lockstep_over_an_os_bus_computes_without_a_lost_neighbour_after_its_timeout(
        lib, codec) -> None:
    """`hil ecu` in lockstep does not wait for ever for a lost neighbour frame: after
    EcuNode.LOCKSTEP_NEIGHBOUR_TIMEOUT_S it computes DEGRADED (extrapolated), and the C
    program, as the launcher configures it, does the same at the same instant."""
    timeout = EcuNode.LOCKSTEP_NEIGHBOUR_TIMEOUT_S
    pair, plant = Pair(lib, codec, lockstep_timeout=timeout), Plant(codec, seed=5)
    _start(pair, plant)
    _cycle(pair, plant, 0)
    _cycle(pair, plant, 1, skip=(6,))
    pair.advance(0.9 * timeout)
    assert len(_commands(pair.c_out, codec)) == 1
    pair.advance(0.2 * timeout)
    commands = _commands(pair.c_out, codec)
    assert [(c["Cycle"], c["Status"]) for c in commands] == [
        (0, CommandStatus.OK), (1, CommandStatus.DEGRADED)]
    _cycle(pair, plant, 2)
    assert _commands(pair.c_out, codec)[-1]["Status"] == CommandStatus.OK
    assert pair.c.cycles("degraded") == 1 == pair.py.cycles_degraded
    pair.assert_same_frames()


def test_old_state_frames_are_refused_by_the_cycle_guard(lib, codec) -> None:
    """docs/interface.md, "What a receiver uses": a frame whose Cycle is not newer is
    refused (2.), and so is a counter jump its Cycle does not explain (3.)."""
    pair, plant = Pair(lib, codec), Plant(codec, seed=4)
    _start(pair, plant)
    _cycle(pair, plant, 0)
    old = plant.state(2, 0)  # a new counter, an old cycle
    _cycle(pair, plant, 1, skip=(2,))
    pair.feed(*old)
    assert pair.c.count(layout.state_id(2), "stale") == 1
    assert len(_commands(pair.c_out, codec)) == 1  # cycle 1 still waits for ECU2
    # cycle 1, but its counter is 3 on from the newest frame used (cycle 0's): inserted
    pair.feed(*plant.state(2, 1))
    assert pair.c.count(layout.state_id(2), "out_of_sequence") == 1
    assert len(_commands(pair.c_out, codec)) == 1
    _cycle(pair, plant, 2)  # in step with the counter E2E took over: SYNC, used
    assert pair.c.count(layout.state_id(2), "some_lost") == 1
    assert [c["Cycle"] for c in _commands(pair.c_out, codec)] == [0, 2]
    assert pair.c.cycles("skipped") == 1
    pair.assert_same_frames()
    pair.assert_same_counters()


def test_a_plant_with_another_cycle_or_train_gets_a_fault(lib, codec) -> None:
    for kwargs, words in (({"period_us": 2000}, "cycle is 2000 us"),
                          ({"carriages": 5}, "runs 5 carriages")):
        pair, plant = Pair(lib, codec), Plant(codec)
        for frame in plant.control(RunState.STARTING, **kwargs):
            pair.feed(*frame)
        assert pair.c.finished and pair.c.exit_code == 1 and words in pair.c.reason
        status = codec.clone().decode(*pair.c_out[-1]).values
        assert status["NodeState"] == NodeState.FAULT
        assert pair.c_out == pair.net.out  # the Python node says the same


def test_a_configuration_that_contradicts_run_info_is_a_fault(lib, codec) -> None:
    config = c_ecu.config_text(load_scenario("case1").build_controller(K - 1), K)
    config = config.replace("mass = 19500.0", "mass = 19000.0")
    pair, plant = Pair(lib, codec, config=config, python=False), Plant(codec)
    for frame in plant.control(RunState.STARTING):
        pair.feed(*frame)
    assert pair.c.finished and pair.c.exit_code == 1
    assert "Mass is 19500, this ECU's 19000" in pair.c.reason


def test_from_run_info_alone_ready_only_once_the_parameters_are_in(lib, codec) -> None:
    pair, plant = Pair(lib, codec, config="", python=False), Plant(codec)
    frames = plant.control(RunState.STARTING)
    pair.feed(*frames[0])  # PLANT_Control: parameters still missing
    assert pair.c.state == NodeState.BOOT and not pair.c_out
    for frame in frames[1:]:
        pair.feed(*frame)
    assert pair.c.state == NodeState.READY
    assert len(pair.c_out) == 1 and pair.c_out[0][0] == layout.status_id(K)


def test_heartbeats_every_100_ms_while_ready_and_silence_ends_the_node(lib, codec) -> None:
    pair, plant = Pair(lib, codec), Plant(codec)
    for frame in plant.control(RunState.STARTING):
        pair.feed(*frame)
    for _ in range(11):
        pair.advance(0.05)  # to 0.55 s
    beats = [d for i, d in pair.c_out if i == layout.status_id(K)]
    assert len(beats) == 1 + 5  # the answer to STARTING, then one per 100 ms
    assert beats == [d for i, d in pair.net.out if i == layout.status_id(K)]  # as Python's
    assert not pair.c.finished
    pair.advance(120.0)
    assert pair.c.finished and pair.c.exit_code == 1
    assert "no frame from PLANT for 120 s (start-up)" in pair.c.reason


def test_aborted_exits_3_and_invalid_control_frames_are_counted(lib, codec) -> None:
    pair, plant = Pair(lib, codec, python=False), Plant(codec)
    _start(pair, plant)
    frame_id, data = plant.frame(layout.CONTROL, {"RunState": 2, "Carriages": N,
                                                  "CyclePeriod": 1000, "Mode": 0, "Cycle": 0})
    bad = bytearray(data)
    bad[1] = (bad[1] & 0x0F) | 0xF0  # RunState 15 does not exist
    bad[0] = binding.e2e_crc(lib, codec.message(frame_id).data_id, bytes(bad))
    pair.feed(frame_id, bytes(bad))
    assert pair.c.count(layout.CONTROL_ID, "decode_errors") == 1 and not pair.c.finished
    for frame in plant.control(RunState.ABORTED):
        pair.feed(*frame)
    assert pair.c.finished and pair.c.exit_code == 3 and "aborted" in pair.c.reason


def test_a_negative_lockstep_neighbour_timeout_is_refused_with_its_name(lib) -> None:
    controller = load_scenario("case1").build_controller(K - 1)
    text = c_ecu.config_text(controller, K, lockstep_neighbour_timeout=-1.0)
    with pytest.raises(c_ecu.CEcuError, match="lockstep_neighbour_timeout -1 is negative"):
        binding.CNode(lib, text, K, 0.0)
