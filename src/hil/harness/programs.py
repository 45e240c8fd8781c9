"""Nodes of a bus run that are programs, not forks: the C reference ECU (src/ecu/c).

`launch` supervises a `ProgramNode` the way it supervises its forked children: the same
`pid`, `sentinel`, `exitcode`, `terminate`, `kill` and `join`, SIGTERM should the
launcher die, SIGINT left to the launcher.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
from pathlib import Path

from bus.factory import BusSpec, parse_bus_spec
from ecu.c import config_text
from ecu.controller import ConsensusBrakeController
from ecu.node import EcuNode
from hil.scenario import Scenario, ScenarioError


def _preexec() -> None:
    """In the child before exec: die with the launcher, leave Ctrl-C to it."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class ProgramNode:
    """A program with the part of `multiprocessing.Process` the launcher uses.

    The sentinel is the read end of a pipe whose write end only the program holds, so
    it turns readable when the program exits, as a process sentinel does.
    """

    def __init__(self, argv: list[str], name: str) -> None:
        self.argv, self.name = argv, name
        self.pid: int | None = None
        self.sentinel = -1
        self._popen: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        read, write = os.pipe()
        try:
            self._popen = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL,
                                           pass_fds=(write,), preexec_fn=_preexec)
        except BaseException:
            os.close(read)
            raise
        finally:
            os.close(write)
        self.pid, self.sentinel = self._popen.pid, read

    @property
    def exitcode(self) -> int | None:
        """None while running, the exit code, or -N when killed by signal N."""
        return None if self._popen is None else self._popen.poll()

    def terminate(self) -> None:
        if self._popen is not None and self.exitcode is None:
            self._popen.terminate()

    def kill(self) -> None:
        if self._popen is not None and self.exitcode is None:
            self._popen.kill()

    def join(self, timeout: float | None = None) -> None:
        if self._popen is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._popen.wait(timeout)

    def __del__(self) -> None:
        if self.sentinel >= 0:
            with contextlib.suppress(OSError):
                os.close(self.sentinel)


def c_ecu_node(k: int, scenario: Scenario, bus: str | BusSpec, out: Path, program: Path, *,
               diagnostics: bool = True) -> ProgramNode:
    """The C ECU of carriage k on the SocketCAN channel of `bus`, configured with the
    parameters of the scenario's controller of carriage k (written to out/c-ecuK.conf);
    its counters go to out/c-ecuK.json when it exits."""
    controller = scenario.build_controller(k - 1)
    if not isinstance(controller, ConsensusBrakeController):
        raise ScenarioError(scenario.source, "controller.law",
                            "the C ECU implements the paper's law only (law = \"paper\")")
    config = out / f"c-ecu{k}.conf"
    config.write_text(config_text(  # lockstep over the OS bus: as `hil ecu`'s Python node
        controller, k, diagnostics=diagnostics,
        lockstep_neighbour_timeout=EcuNode.LOCKSTEP_NEIGHBOUR_TIMEOUT_S), encoding="ascii")
    channel = (bus if isinstance(bus, BusSpec) else parse_bus_spec(bus)).channel
    return ProgramNode([str(program), str(k), "--bus", str(channel), "--config", str(config),
                        "--stats", str(out / f"c-ecu{k}.json"), "--quiet"], f"hil-c-ecu{k}")
