"""ctypes binding of librailbrake_ecu.so: the C ECU's law, node and E2E inside Python.

For tests and for running the C node in the embedded harness (`NetworkCNode`): the
same object code as the program, driven without SocketCAN. Build the library first
(`ecu.c.build()` or `make -C src/ecu/c`).
"""

from __future__ import annotations

import ctypes
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import can

from bus import layout
from bus.codec import Decoded
from bus.frame import Frame
from bus.network import Network
from ecu.c import LIBRARY, CEcuError, config_text, default_build_dir
from ecu.controller import ConsensusBrakeController, ControlOutput

_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_ubyte_p = ctypes.POINTER(ctypes.c_ubyte)

#: rb_api_node_count's `which` ("sm_state" is the ID's E2E_SM state, see SM_STATES).
COUNTERS = ("received", "wrong_crc", "repeated", "wrong_sequence", "some_lost", "lost",
            "no_new_data", "stale", "decode_errors", "sm_state", "out_of_sequence",
            "sm_invalid")
#: rb_api_node_cycles' `which` ("drops": times a neighbour was dropped from the law).
CYCLES = ("computed", "degraded", "skipped", "sent", "drops")
#: rb_e2e_status by value (E2E_P01CheckStatusType)
E2E_STATUS = ("OK", "NONEWDATA", "WRONGCRC", "SYNC", "INITIAL", "REPEATED", "OKSOMELOST",
              "WRONGSEQUENCE")
#: rb_e2e_sm_state by value (E2E_SMStateType)
SM_STATES = ("VALID", "DEINIT", "NODATA", "INIT", "INVALID")


class E2ESenderStruct(ctypes.Structure):
    """rb_e2e_sender"""

    _fields_ = [("data_id", ctypes.c_uint16), ("counter", ctypes.c_uint8)]


class _RbFrame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("len", ctypes.c_uint8),
                ("data", ctypes.c_uint8 * 8)]


def load(build_dir: Path | None = None) -> ctypes.CDLL:
    """The library with its prototypes declared; CEcuError if it was not built."""
    path = (build_dir or default_build_dir()) / LIBRARY
    if not path.exists():
        raise CEcuError(f"{path} does not exist: build it with `make -C src/ecu/c`")
    lib = ctypes.CDLL(str(path))
    err = (ctypes.c_char_p, ctypes.c_size_t)
    lib.rb_api_node_create.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_double, *err]
    lib.rb_api_node_create.restype = ctypes.c_void_p
    lib.rb_api_node_destroy.argtypes = [ctypes.c_void_p]
    lib.rb_api_node_destroy.restype = None
    for name in ("rb_api_node_state", "rb_api_node_finished", "rb_api_node_exit_code"):
        getattr(lib, name).argtypes = [ctypes.c_void_p]
        getattr(lib, name).restype = ctypes.c_int
    lib.rb_api_node_deadline.argtypes = [ctypes.c_void_p]
    lib.rb_api_node_deadline.restype = ctypes.c_double
    lib.rb_api_node_reason.argtypes = [ctypes.c_void_p]
    lib.rb_api_node_reason.restype = ctypes.c_char_p
    lib.rb_api_node_cycles.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.rb_api_node_cycles.restype = ctypes.c_ulong
    lib.rb_api_node_count.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int]
    lib.rb_api_node_count.restype = ctypes.c_ulong
    lib.rb_api_node_last_output.argtypes = [ctypes.c_void_p, _c_double_p]
    lib.rb_api_node_last_output.restype = None
    lib.rb_node_receive.argtypes = [ctypes.c_void_p, ctypes.c_uint32, _c_ubyte_p,
                                    ctypes.c_uint8, ctypes.c_double]
    lib.rb_node_receive.restype = None
    lib.rb_node_tick.argtypes = [ctypes.c_void_p, ctypes.c_double]
    lib.rb_node_tick.restype = ctypes.c_double
    lib.rb_node_idle.argtypes = [ctypes.c_void_p]
    lib.rb_node_idle.restype = None
    lib.rb_node_pending.argtypes = [ctypes.c_void_p]
    lib.rb_node_pending.restype = ctypes.c_bool
    lib.rb_node_pop.argtypes = [ctypes.c_void_p, ctypes.POINTER(_RbFrame)]
    lib.rb_node_pop.restype = ctypes.c_int
    lib.rb_api_law_create.argtypes = [ctypes.c_char_p, ctypes.c_int, *err]
    lib.rb_api_law_create.restype = ctypes.c_void_p
    lib.rb_api_law_destroy.argtypes = [ctypes.c_void_p]
    lib.rb_api_law_destroy.restype = None
    lib.rb_api_law_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                                    ctypes.c_double, _c_double_p, _c_double_p, ctypes.c_int,
                                    _c_double_p]
    lib.rb_api_law_step.restype = None
    lib.rb_api_default_gains.argtypes = [_c_double_p]
    lib.rb_api_default_gains.restype = None
    lib.rb_api_carriages.argtypes = []
    lib.rb_api_carriages.restype = ctypes.c_int
    lib.rb_api_dbc_sha256.argtypes = []
    lib.rb_api_dbc_sha256.restype = ctypes.c_char_p
    lib.rb_e2e_crc.argtypes = [ctypes.c_uint16, _c_ubyte_p]
    lib.rb_e2e_crc.restype = ctypes.c_uint8
    lib.rb_e2e_protect.argtypes = [ctypes.POINTER(E2ESenderStruct), _c_ubyte_p]
    lib.rb_e2e_protect.restype = None
    lib.rb_api_e2e_receiver_create.argtypes = [ctypes.c_uint16]
    lib.rb_api_e2e_receiver_create.restype = ctypes.c_void_p
    lib.rb_api_e2e_receiver_destroy.argtypes = [ctypes.c_void_p]
    lib.rb_api_e2e_receiver_destroy.restype = None
    for name in ("rb_api_e2e_check",):
        getattr(lib, name).argtypes = [ctypes.c_void_p, _c_ubyte_p]
        getattr(lib, name).restype = ctypes.c_int
    for name in ("rb_api_e2e_no_new_data", "rb_api_e2e_lost", "rb_api_e2e_sm_state"):
        getattr(lib, name).argtypes = [ctypes.c_void_p]
        getattr(lib, name).restype = ctypes.c_int
    return lib


def _bytes8(data: bytes | bytearray) -> ctypes.Array[ctypes.c_ubyte]:
    if len(data) != 8:
        raise ValueError(f"8 bytes expected, got {len(data)}")
    return (ctypes.c_ubyte * 8)(*data)


def e2e_crc(lib: ctypes.CDLL, data_id: int, data: bytes) -> int:
    """The C ECU's E2E CRC of an 8-byte frame."""
    return int(lib.rb_e2e_crc(data_id, _bytes8(data)))


def e2e_protect(lib: ctypes.CDLL, data_id: int, counter: int, data: bytes) -> bytes:
    """The frame the C ECU sends with `counter` (bits 8..11 and byte 0 replaced)."""
    sender = E2ESenderStruct(data_id, counter)
    buffer = _bytes8(data)
    lib.rb_e2e_protect(ctypes.byref(sender), buffer)
    return bytes(buffer)


class E2EChecker:
    """The C ECU's E2E_P01Check and E2E_SM of one frame ID."""

    def __init__(self, lib: ctypes.CDLL, data_id: int) -> None:
        self._lib = lib
        self._state = lib.rb_api_e2e_receiver_create(data_id)
        if not self._state:
            raise MemoryError("rb_api_e2e_receiver_create")

    def check(self, data: bytes) -> str:
        """The E2E_P01CheckStatusType name of this frame's check."""
        return E2E_STATUS[self._lib.rb_api_e2e_check(self._state, _bytes8(data))]

    def no_new_data(self) -> str:
        return E2E_STATUS[self._lib.rb_api_e2e_no_new_data(self._state)]

    @property
    def lost(self) -> int:
        return int(self._lib.rb_api_e2e_lost(self._state))

    @property
    def sm_state(self) -> str:
        return SM_STATES[self._lib.rb_api_e2e_sm_state(self._state)]

    def __del__(self) -> None:
        if getattr(self, "_state", None):
            self._lib.rb_api_e2e_receiver_destroy(self._state)
            self._state = None


class CLaw:
    """The C control law of one carriage, stepped like `ConsensusBrakeController.step`."""

    def __init__(self, lib: ctypes.CDLL, config: str, k: int, n: int) -> None:
        self._lib = lib
        self.n = n
        error = ctypes.create_string_buffer(300)
        self._law = lib.rb_api_law_create(config.encode(), k, error, len(error))
        if not self._law:
            raise CEcuError(f"rb_api_law_create: {error.value.decode()}")

    def step(self, t: float, x: float, v: float, vs: Sequence[float], xs: Sequence[float],
             brake_limited: bool = False) -> ControlOutput:
        """vs, xs: every carriage's velocity and position (n entries, 0-based)."""
        out = (ctypes.c_double * 7)()
        self._lib.rb_api_law_step(self._law, t, x, v, (ctypes.c_double * self.n)(*vs),
                                  (ctypes.c_double * self.n)(*xs), int(brake_limited), out)
        return ControlOutput(out[0], out[1], out[2], out[3], out[4], out[5], out[6] != 0.0)

    def close(self) -> None:
        if self._law:
            self._lib.rb_api_law_destroy(self._law)
            self._law = None

    def __del__(self) -> None:
        self.close()


class CNode:
    """The C ECU node: frames in, frames out, the time given by the caller."""

    def __init__(self, lib: ctypes.CDLL, config: str | None, k: int, now: float) -> None:
        self._lib = lib
        error = ctypes.create_string_buffer(300)
        text = None if config is None else config.encode()
        self._node = lib.rb_api_node_create(text, k, now, error, len(error))
        if not self._node:
            raise CEcuError(f"rb_api_node_create: {error.value.decode()}")
        self.k = k

    def receive(self, frame_id: int, data: bytes, now: float) -> None:
        buffer = (ctypes.c_ubyte * max(len(data), 1))(*data)
        self._lib.rb_node_receive(self._node, frame_id, buffer, len(data), now)

    def tick(self, now: float) -> float:
        return float(self._lib.rb_node_tick(self._node, now))

    def idle(self) -> None:
        """Lockstep, nothing more can come: compute a waiting cycle with what is in."""
        self._lib.rb_node_idle(self._node)

    @property
    def pending(self) -> bool:
        """A cycle has started (own sensor frame in) and is not computed yet."""
        return bool(self._lib.rb_node_pending(self._node))

    def pop_all(self) -> list[tuple[int, bytes]]:
        frames = []
        frame = _RbFrame()
        while self._lib.rb_node_pop(self._node, ctypes.byref(frame)):
            frames.append((int(frame.id), bytes(frame.data[: frame.len])))
        return frames

    @property
    def state(self) -> int:
        return int(self._lib.rb_api_node_state(self._node))

    @property
    def finished(self) -> bool:
        return bool(self._lib.rb_api_node_finished(self._node))

    @property
    def exit_code(self) -> int:
        return int(self._lib.rb_api_node_exit_code(self._node))

    @property
    def reason(self) -> str:
        return (self._lib.rb_api_node_reason(self._node) or b"").decode()

    @property
    def deadline(self) -> float:
        return float(self._lib.rb_api_node_deadline(self._node))

    def cycles(self, which: str) -> int:
        return int(self._lib.rb_api_node_cycles(self._node, CYCLES.index(which)))

    def count(self, frame_id: int, which: str) -> int:
        return int(self._lib.rb_api_node_count(self._node, frame_id, COUNTERS.index(which)))

    def sm_state(self, frame_id: int) -> str:
        """The E2E_SM state of the node's receiver of `frame_id`."""
        return SM_STATES[self.count(frame_id, "sm_state")]

    def last_output(self) -> tuple[float, ...]:
        out = (ctypes.c_double * 6)()
        self._lib.rb_api_node_last_output(self._node, out)
        return tuple(out)

    def close(self) -> None:
        if self._node:
            self._lib.rb_api_node_destroy(self._node)
            self._node = None

    def __del__(self) -> None:
        self.close()


class NetworkCNode:
    """The C node on a `Network`, shaped like `ecu.node.EcuNode` for `run_embedded`.

    Usable as `run_embedded(..., ecu_factory=...)`: it hands the raw bytes of every frame
    it subscribed to to the C node (the Python codec's verdict is not used) and puts the
    C node's frames on the bus as they are.
    """

    def __init__(self, lib: ctypes.CDLL, k: int, n: int, dt: float,
                 controller: ConsensusBrakeController, network: Network, *,
                 neighbour_timeout: float | None = None, diagnostics: bool = True,
                 config: str | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 **python_only: object) -> None:
        """`python_only`: options of the Python node the C node does not have
        (sensor_timeout, plausible_accel, monitor: ecu.node.EcuNode); ignored."""
        del neighbour_timeout, python_only  # the C node takes the mode from PLANT_Control
        self.k, self.n, self.dt = k, n, dt
        self.network = network
        self.clock = clock
        text = config if config is not None else config_text(controller, k,
                                                              diagnostics=diagnostics)
        self.node = CNode(lib, text, k, clock())
        self.fault: str | None = None
        self.deadline: float | None = None
        ids = [layout.CONTROL_ID, layout.RUN_INFO_ID, layout.sensor_id(k)]
        ids += [layout.state_id(j) for j in range(1, n + 1) if j != k]
        for frame_id in ids:
            network.subscribe(frame_id, self._on_frame)

    @property
    def cycles_computed(self) -> int:
        return self.node.cycles("computed")

    @property
    def cycles_degraded(self) -> int:
        return self.node.cycles("degraded")

    @property
    def cycles_skipped(self) -> int:
        return self.node.cycles("skipped")

    @property
    def drops(self) -> int:
        """Times a neighbour was dropped from the law (`EcuNode.drops`)."""
        return self.node.cycles("drops")

    @property
    def pending(self) -> bool:
        """A cycle waits to be computed (`EcuNode.pending`: the harness then calls
        `on_idle` in lockstep when nothing more can come)."""
        return self.node.pending

    def counters(self) -> dict[str, int]:
        """The cycle counters the C node has of `EcuNode.counters` (it has no sensor
        watchdog and no restart)."""
        node = self.node
        return {"computed": node.cycles("computed"), "degraded": node.cycles("degraded"),
                "skipped": node.cycles("skipped"), "neighbour_drops": node.cycles("drops")}

    def _on_frame(self, decoded: Decoded, msg: can.Message) -> None:
        self.node.receive(msg.arbitration_id, bytes(msg.data), self.clock())
        self._after()

    def on_deadline(self) -> None:
        self.node.tick(self.clock())
        self._after()

    def on_idle(self) -> None:
        """Lockstep, nothing more can come: compute with what is in (`EcuNode.on_idle`)."""
        self.node.idle()
        self._after()

    def _after(self) -> None:
        """Send what the C node put out, as `Network.send` does a Python node's frames:
        through a fault injector's `tx_filter` if there is one, then `transmit`."""
        network = self.network
        tx_filter = network.tx_filter
        for frame_id, data in self.node.pop_all():
            frame = Frame.make(frame_id, data, network.clock())
            for out in tx_filter(frame) if tx_filter is not None else (frame,):
                network.transmit(out)
        deadline = self.node.deadline
        self.deadline = None if math.isinf(deadline) else deadline
        if self.node.finished and self.node.exit_code == 1:
            self.fault = self.node.reason
