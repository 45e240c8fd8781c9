"""The reference brake ECU in C (this directory), seen from Python.

The C sources are built from `dbc/train.dbc` and `docs/interface.md` only (README.md
here says how); this module is what the launcher and the tests need around them:
where the program is, how to build it on demand, and the configuration file that gives
the C ECU of carriage k exactly the parameters the Python controller of that carriage
has (`config_text`). pip install never builds C: the build happens in `make -C
src/ecu/c` or through `build()`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

from bus.errors import InputError
from ecu.controller import ConsensusBrakeController
from ecu.errors import EcuError

SOURCE_DIR = Path(__file__).resolve().parent
PROGRAM = "railbrake-ecu"
LIBRARY = "librailbrake_ecu.so"
#: Environment variable naming the program, overriding the default build location.
PROGRAM_ENV = "RAILBRAKE_C_ECU"


class CEcuError(EcuError, InputError):
    """The C ECU cannot be built or found (no cc, no make, a compiler error)."""


def default_build_dir() -> Path:
    """Where `make -C src/ecu/c` puts the program: src/ecu/c/build."""
    return SOURCE_DIR / "build"


def program_path(build_dir: Path | None = None) -> Path:
    """The program: $RAILBRAKE_C_ECU if set (and no build dir given), else in the build dir."""
    if build_dir is None and os.environ.get(PROGRAM_ENV):
        return Path(os.environ[PROGRAM_ENV])
    return (build_dir or default_build_dir()) / PROGRAM


def build(build_dir: Path | None = None, *, dbc: Path | None = None,
          timeout: float = 300.0) -> Path:
    """Run `make` (generation from the DBC, compile, link); returns the build dir.

    Raises CEcuError with the compiler's output on failure.
    """
    for tool in ("make", "cc"):
        if shutil.which(tool) is None:
            raise CEcuError(f"building the C ECU needs `{tool}` on PATH")
    target = build_dir or default_build_dir()
    argv = ["make", "-C", str(SOURCE_DIR), f"BUILD={target}", f"PYTHON={sys.executable}"]
    if dbc is not None:
        argv.append(f"DBC={Path(dbc).resolve()}")
    result = subprocess.run(argv, capture_output=True, text=True, timeout=timeout,
                            check=False)
    if result.returncode != 0:
        raise CEcuError(f"building the C ECU failed ({' '.join(argv)}):\n"
                        f"{result.stdout[-3000:]}{result.stderr[-3000:]}")
    return target


def _number(value: float) -> str:
    """A double as text that strtod reads back to the same bits (repr round-trips)."""
    return repr(float(value))


def config_text(controller: ConsensusBrakeController, k: int, *,
                diagnostics: bool = True, lockstep_neighbour_timeout: float = 0.0) -> str:
    """The C ECU configuration of carriage k (1-based) that `controller` embodies.

    Every parameter is written, so the C ECU uses the doubles of the Python controller
    bit for bit (PLANT_RunInfo carries them as float32) and checks them against the
    plant's announcement. `lockstep_neighbour_timeout`: in lockstep, how long after its
    sensor frame the node computes without a missing neighbour; 0 (in-process: the
    harness forces the cycle when nothing moves), or the OS-level driver's
    `EcuNode.LOCKSTEP_NEIGHBOUR_TIMEOUT_S`, as the launcher writes it.
    """
    i = k - 1
    if controller.index != i:
        raise ValueError(f"controller is for carriage {controller.index + 1}, not {k}")
    offsets = controller.displacement_offsets
    lines = [
        f"# C ECU configuration of carriage {k}: the parameters of ecu.controller for it.",
        f"carriage = {k}",
        f"cycle_period_us = {round(controller.dt * 1e6)}",
        f"dt = {_number(controller.dt)}",
        f"mass = {_number(controller.mass)}",
        f"curve_v0 = {_number(controller.curve.v0)}",
        f"curve_decel = {_number(controller.curve.decel)}",
    ]
    if i - 1 in offsets:
        lines.append(f"gap_ahead = {_number(-offsets[i - 1])}")
    if i + 1 in offsets:
        lines.append(f"gap_behind = {_number(offsets[i + 1])}")
    for field in fields(controller.gains):
        lines.append(f"{field.name} = {_number(getattr(controller.gains, field.name))}")
    for field in fields(controller.switches):
        lines.append(f"{field.name} = {str(getattr(controller.switches, field.name)).lower()}")
    lines.append(f"diagnostics = {str(diagnostics).lower()}")
    lines.append(f"lockstep_neighbour_timeout = {_number(lockstep_neighbour_timeout)}")
    return "\n".join(lines) + "\n"
