"""Scenario files: the shipped ones load, bad ones are refused with a precise message."""

from importlib import resources

import pytest

from hil.scenario import ScenarioError, builtin_names, load_scenario, load_text


def test_builtin_scenarios_load():
    names = builtin_names()
    assert {"case1", "case2", "case3", "case3-no-u3", "case1-dry-rail"} <= set(names)
    for name in names:
        s = load_scenario(name)
        # the paper's 1 ms, or the 10 ms CAN cycle of the metro versions
        assert s.n == 6 and s.dt == (0.01 if "-metro" in name else 0.001)
        assert s.curve.v0 == pytest.approx(25.0)
        assert s.params.masses == (18000, 21000, 19500, 20000, 19700, 22000)
    assert load_scenario("case3-no-u3").switches.compensation is False
    assert load_scenario("case3").switches.compensation is True
    case2 = load_scenario("case2")
    worst = min(case2.params.adhesion_events, key=lambda e: e.mu)
    assert worst.carriage == 2 and worst.start == 3.5 and worst.duration == 1.0


BASE = (resources.files("hil.scenario") / "builtin" / "case1.toml").read_text(encoding="utf-8")


def bad(text_from, text_to, count=1):
    assert text_from in BASE, text_from
    return BASE.replace(text_from, text_to, count)


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        (bad("hardening = 0.5", "hardening = 0.5\nhardnening = 1"), "train.hardnening",
         "unknown key"),
        (bad("end = 25.0", 'end = "long"'), "run.end", "expected a number"),
        (bad("mass = [18000,", "mass = [0,"), "train.mass[0]", "must be positive"),
        (bad("mass = [18000,", "mass = [-5,"), "train.mass[0]", "must be positive"),
        (bad("v0_kmh = [88, 93,", "v0_kmh = [93,"), "train.v0_kmh", "has 5 entries, expected 6"),
        (bad("[controller]", "[[skid]]\ncarriage = 2\nstart = 30.0\nduration = 1.0\nmu = 0.1\n\n"
             "[controller]"), "skid[0].start", "outside the run"),
        (bad("[controller]", "[[skid]]\ncarriage = 9\nstart = 1.0\nduration = 1.0\nmu = 0.1\n\n"
             "[controller]"), "skid[0].carriage", "must be in [1, 6]"),
        (bad("[controller]", "[[disturbance]]\ncarriage = 1\namplitude = 1.0\nfrequency = 1.0\n"
             "start = 99.0\n\n[controller]"), "disturbance[0].start", "outside the run"),
        (bad("alpha1 = 120.0", "alpha_1 = 120.0"), "controller.alpha_1", "unknown key"),
        (bad("carriages = 6", "carriages = 6.5"), "train.carriages", "expected an integer"),
        (bad("[run]", "[run]\n[run]"), "(syntax)", ""),
        (bad("[curve]", "[curv]"), "curve", "missing (is 'curv' a typo for it?)"),
        (bad("gap = 10.0", "gapp = 10.0"), "train.gap", "is 'gapp' a typo"),
        (bad('adhesion = "unlimited"', 'adhesion = "unlimted"'), "train.adhesion",
         'expected "unlimited" or a number'),
        (bad("dt = 0.001", "dt = 0.1"), "run.dt", "PLANT_Control.CyclePeriod"),
    ],
)
def test_bad_files_name_file_key_and_reason(tmp_path, text, key, reason):
    path = tmp_path / "broken.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    msg = str(info.value)
    assert msg.startswith(str(path)), msg
    assert info.value.key == key, msg
    assert reason in msg


def test_missing_file_lists_builtins():
    with pytest.raises(ScenarioError, match="built-in: case1"):
        load_scenario("no-such-case")


def test_load_text_round_trip_keeps_source_text():
    s = load_text(BASE, "x.toml")
    assert s.text == BASE and s.name == "case1"


def test_overlapping_skids_make_one_window_that_ends_with_the_last():
    """Two skids on carriage 2 (0.6-1.0 s and 0.8-1.1 s): adhesion is back at 1.1 s, not
    at 1.0 (the metrics' recovery starts there); a later skid is a window of its own."""
    text = load_scenario("case1").text + "".join(
        f"\n[[skid]]\ncarriage = {c}\nstart = {a}\nduration = {d}\nmu = 0.05\n"
        for c, a, d in ((2, 0.6, 0.4), (2, 0.8, 0.3), (5, 1.1, 0.2), (4, 2.0, 0.5)))
    events = [e for e in load_text(text, "x.toml").events if e[1].startswith("adhesion")]
    assert events == [(0.6, "adhesion loss"), (1.3, "adhesion recovered"),
                      (2.0, "adhesion loss"), (2.5, "adhesion recovered")]
    with pytest.raises(ScenarioError, match=r"skid\[0\]\.duration: the skid ends at 25\.6 s"):
        load_text(text.replace("duration = 0.4", "duration = 25.0"), "x.toml")
