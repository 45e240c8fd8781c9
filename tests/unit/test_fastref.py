"""The compiled reference loop (hil.harness._fastref) gives the pure-Python loop's trace,
array for array and bit for bit, and its runaway; where it does not model a run, the
Python loop runs.

The extension is built by `pip install -e .` (setup.py) where a C compiler is there; it
is optional, so outside CI a machine without one skips these tests with a message. Under
CI=true it must be there.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.harness import reference
from hil.harness.reference import PURE_PYTHON_ENV, compiled_loop, run_reference
from hil.harness.runaway import RunawayError
from hil.scenario import load_scenario

try:
    from hil.harness import _fastref  # noqa: F401
    BUILT = True
except ImportError:
    BUILT = False

if not BUILT and os.environ.get("CI") != "true":
    pytest.skip("hil.harness._fastref is not built: reinstall with a C compiler "
                "(pip install -e '.[test]' builds it with cc/gcc and the Python headers)",
                allow_module_level=True)

SIGNALS = ("t", "v_ref", "v", "x", "phi", "applied", "limited", "dl", "coupler", "u",
           "phi_hat", "u1", "u2", "u3", "slip", "wsp")


def test_the_extension_is_built() -> None:
    """Under CI the build must not have quietly fallen back to Python."""
    assert BUILT, "setup.py did not build hil.harness._fastref (see pip install -v)"
    assert sys.version_info >= (3, 12) or compiled_loop(
        load_scenario("case1"), load_scenario("case1").build_model(),
        [load_scenario("case1").build_controller(i) for i in range(6)]) is not None


def _both(scenario, monkeypatch: pytest.MonkeyPatch):
    """(python trace or error, compiled trace or error); the compiled loop does run it."""
    monkeypatch.delenv(PURE_PYTHON_ENV, raising=False)
    assert compiled_loop(scenario, scenario.build_model(),
                         [scenario.build_controller(i) for i in range(scenario.n)]) is not None
    out = []
    for pure in (True, False):
        if pure:
            monkeypatch.setenv(PURE_PYTHON_ENV, "1")
        else:
            monkeypatch.delenv(PURE_PYTHON_ENV, raising=False)
        try:
            out.append(run_reference(scenario))
        except RunawayError as exc:
            out.append(exc)
    return out


def _assert_same(a, b) -> None:
    if isinstance(a, RunawayError) or isinstance(b, RunawayError):
        assert type(a) is type(b) and str(a) == str(b)
        a, b = a.trace, b.trace
    assert a.length == b.length
    for name in SIGNALS:
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


@pytest.mark.parametrize("name", ["case1", "case1-dry-rail", "case2", "case3",
                                  "case3-no-u3"])
def test_builtin_cases_are_the_pythons_bit_for_bit(name: str, monkeypatch) -> None:
    scenario = load_scenario(name)
    python, compiled = _both(scenario, monkeypatch)
    _assert_same(python, compiled)
    assert python.length == scenario.steps


@pytest.mark.parametrize("n", [2, 3, 16, 64])
def test_other_train_lengths(n: int, monkeypatch) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    try:
        from trains import train_scenario
    finally:
        sys.path.pop(0)
    python, compiled = _both(train_scenario(n, 1.0), monkeypatch)
    _assert_same(python, compiled)


def test_a_runaway_stops_at_the_same_step_with_the_same_error(monkeypatch) -> None:
    """Table 2's α1 diverges at 1 ms for n = 16 (docs/paper-notes.md)."""
    python, compiled = _both(load_scenario("case1").with_carriages(16).with_end(1.0),
                             monkeypatch)
    assert isinstance(python, RunawayError)
    _assert_same(python, compiled)


def _variant(tmp_path: Path, name: str, edit) -> object:
    text = (Path(reference.__file__).parents[1] / "scenario" / "builtin"
            / "case2.toml").read_text()
    path = tmp_path / f"{name}.toml"
    path.write_text(edit(text))
    return load_scenario(path)


VARIANTS = {
    # base adhesion on every carriage and the skids on top: the clamp acts all run long
    "low-adhesion": lambda t: t.replace('adhesion = "unlimited"', "adhesion = 0.09"),
    # a term switched off, other gains, another period
    "no-potential": lambda t: t + "\n[controller.terms]\npotential = false\nconsensus = true\n",
    "no-consensus": lambda t: t + "\n[controller.terms]\nconsensus = false\n",
    "slower": lambda t: re.sub(r"dt = 0\.001", "dt = 0.002", t).replace("alpha1 = 120.0",
                                                                      "alpha1 = 60.0"),
    # one track point: the same grade everywhere, on a slope
    "one-point": lambda t: re.sub(r"\[\[track\]\].*?(?=\[\[skid\]\])",
                                  "[[track]]\nposition = 0.0\ngrade = 0.01\ncurvature = 1.0\n\n",
                                  t, flags=re.S),
}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variants_of_a_case(variant: str, tmp_path: Path, monkeypatch) -> None:
    scenario = _variant(tmp_path, variant, VARIANTS[variant]).with_end(6.0)
    base = load_scenario("case2")
    assert (scenario.params, scenario.gains, scenario.switches, scenario.dt) != (
        base.params, base.gains, base.switches, base.dt), "the edit changed nothing"
    python, compiled = _both(scenario, monkeypatch)
    _assert_same(python, compiled)


@pytest.mark.parametrize("name", ["case1-metro", "case1-metro-predictive"])
def test_real_brakes_and_the_predictive_law_run_in_python(name: str) -> None:
    scenario = load_scenario(name)
    model = scenario.build_model()
    assert compiled_loop(scenario, model,
                         [scenario.build_controller(i) for i in range(scenario.n)]) is None


def test_the_environment_variable_asks_for_python(monkeypatch) -> None:
    scenario = load_scenario("case1")
    monkeypatch.setenv(PURE_PYTHON_ENV, "1")
    assert compiled_loop(scenario, scenario.build_model(),
                         [scenario.build_controller(i) for i in range(6)]) is None


def test_progress_is_reported_to_the_end(monkeypatch) -> None:
    monkeypatch.delenv(PURE_PYTHON_ENV, raising=False)
    seen: list[tuple[int, int]] = []
    run_reference(load_scenario("case1").with_end(1.0),
                  progress=lambda k, total: seen.append((k, total)))
    assert seen[-1] == (1000, 1000) and len(seen) > 100
    assert [k for k, _ in seen] == sorted(k for k, _ in seen)


def test_bad_arguments_are_errors_not_crashes() -> None:
    from hil.harness._fastref import Reference

    blank = Reference.__new__(Reference)
    with pytest.raises(RuntimeError, match="before its __init__"):
        blank.run(0, 1, (), None, None, None)
    with pytest.raises(RuntimeError, match="before its __init__"):
        blank.state()
    scenario = load_scenario("case1").with_end(0.01)
    loop = compiled_loop(scenario, scenario.build_model(),
                         [scenario.build_controller(i) for i in range(6)])
    trace = reference.Trace.allocate(6, scenario.steps, scenario.params.masses)
    arrays = (trace.t, trace.v_ref, trace.v, trace.x, trace.phi, trace.applied,
              trace.limited, trace.dl, trace.coupler, trace.u, trace.phi_hat, trace.u1,
              trace.u2, trace.u3)
    with pytest.raises(ValueError, match="outside the trace"):
        loop.run(0, scenario.steps + 1, arrays, None, None, None)
    with pytest.raises(ValueError, match="trace array dl"):
        loop.run(0, 1, (*arrays[:7], trace.u, *arrays[8:]), None, None, None)
    with pytest.raises(ValueError, match="14 trace arrays"):
        loop.run(0, 1, arrays[:5], None, None, None)
    with pytest.raises(ValueError, match="fast reference: n = 1"):
        Reference(0.001, ((), (), ()), ((1.0,),) * 4, (1.0,), ((1.0,), (1.0,)), (0.0,), (),
                  ((None, None),), (None,), (), (), (0.0,), (0.0,), 1.0, 1.0)


def test_an_edited_python_law_is_what_runs(monkeypatch) -> None:
    """A user's change to ecu.controller must not be hidden by the compiled loop (which
    transcribes the law as shipped): the probe sees the disagreement, warns, and the
    Python loop runs the edited law."""
    from ecu.controller import ConsensusBrakeController

    monkeypatch.delenv(PURE_PYTHON_ENV, raising=False)
    monkeypatch.setattr(reference, "_agreement", {})
    shipped = ConsensusBrakeController.step

    def edited(self, *args, **kwargs):  # one more newton of braking, every period
        out = shipped(self, *args, **kwargs)
        return out._replace(u=out.u + 1.0)

    monkeypatch.setattr(ConsensusBrakeController, "step", edited)
    scenario = load_scenario("case2").with_end(0.5)
    with pytest.warns(RuntimeWarning, match="disagrees with this process's Python law"):
        trace = run_reference(scenario)
    assert reference.reference_loop(scenario) == "python"
    monkeypatch.setenv(PURE_PYTHON_ENV, "1")
    python = run_reference(scenario)
    _assert_same(python, trace)
    monkeypatch.setattr(ConsensusBrakeController, "step", shipped)
    monkeypatch.delenv(PURE_PYTHON_ENV)
    monkeypatch.setattr(reference, "_agreement", {})
    assert reference.reference_loop(scenario) == "compiled"
    assert not np.array_equal(run_reference(scenario).u, trace.u)


def test_the_probe_runs_once_per_kind_of_run(monkeypatch) -> None:
    monkeypatch.delenv(PURE_PYTHON_ENV, raising=False)
    monkeypatch.setattr(reference, "_agreement", {})
    calls = []
    probe = reference._run_python
    monkeypatch.setattr(reference, "_run_python",
                        lambda *a, **k: calls.append(a[0].steps) or probe(*a, **k))
    for alpha in (60.0, 90.0, 120.0):  # a sweep's points: one kind of run
        scenario = load_scenario("case1").with_end(0.5)
        from dataclasses import replace
        run_reference(replace(scenario, gains=replace(scenario.gains, alpha1=alpha)))
    assert calls == [reference.PROBE_STEPS]
