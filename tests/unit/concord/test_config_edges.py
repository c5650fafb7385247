"""Edges of a run's configuration (concord/config.py; docs/design.md, "Command line", "Scenario files"): each rule
refuses just past its limit with a one-line ConfigError naming the field, and takes what is just inside it."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from bus_config import defaults as D
from concord import config as C
from concord.config import ConfigError, RunConfig, check_distributed, load_scenario, make_config, validate


def refused(field: str, fn: object, *args: object, **kwargs: object) -> str:
    """The message of the ConfigError ``fn(*args)`` raises, which names ``field`` first, on one line."""
    with pytest.raises(ConfigError) as info:
        fn(*args, **kwargs)  # type: ignore[operator]
    assert info.value.field == field and "\n" not in str(info.value), str(info.value)
    return str(info.value)


def test_a_run_name_starts_with_a_letter_or_digit_and_has_at_most_64_characters() -> None:
    assert make_config({"name": "a" * 64}, {}).name == "a" * 64
    refused("name", make_config, {"name": "a" * 65}, {})
    for bad in (".hidden", "-flag", "_x"):
        refused("name", make_config, {"name": bad}, {})


def test_the_pcc_plant_refuses_a_target_off_its_plane() -> None:
    """docs/design.md, "PCC plant": planar; a target with z != 0 is refused, at make_config and when the
    waypoints are read."""
    refused("target", make_config, {"plant": "pcc", "integrator": "euler", "target": [10.0, 20.0, 5.0]}, {})
    refused("target", RunConfig(plant="pcc", target=[10.0, 20.0, 5.0]).waypoints)
    assert RunConfig(plant="pcc", target=[10.0, 20.0, 0.0]).waypoints().tolist() == [[10.0, 20.0, 0.0]]


def test_a_trajectory_file_is_looked_for_beside_the_scenario_then_as_given(tmp_path: Path) -> None:
    """Beside the scenario if it is there (whatever the case of its suffix), else the path as given."""
    (tmp_path / "w.CSV").write_text("x,y\n1,2\n")
    assert C.trajectory_path("w.CSV", tmp_path) == str(tmp_path / "w.CSV")
    assert C.trajectory_path("elsewhere.csv", tmp_path) == "elsewhere.csv"
    assert C.trajectory_missing("elsewhere.csv", tmp_path) is not None


def test_a_coordinate_must_be_a_finite_number_not_a_bool_nor_a_huge_integer() -> None:
    refused("target", validate, RunConfig(target=[10**400, 0.0]))
    refused("target", validate, RunConfig(target=[True, 0.0]))
    refused("target", validate, RunConfig(target=[1.0, 2.0, 3.0, 4.0]))
    assert validate(RunConfig(target=[1.0, 2.0])).target == [1.0, 2.0, 0.0]  # z = 0 when not given


def test_realtime_integrates_with_euler() -> None:
    refused("integrator", make_config, {}, {"mode": "realtime", "integrator": "rk4"})


def test_the_shape_rule_binds_only_the_consensus_law() -> None:
    """The centralized baseline has no shape term: a shape gain that would unsettle the junctions is no error
    there, and is one under the consensus law."""
    big = {"shape": "continuous", "shape_gain": 1e5}
    refused("shape_gain and dt", make_config, big, {})
    assert make_config({**big, "controller": "centralized"}, {}).controller == "centralized"


def test_gamma_may_be_a_quarter_of_the_robot_but_no_more() -> None:
    """"more than MAX_GAMMA_FRACTION of the robot's length" is refused: exactly that fraction is not."""
    length = D.SEGMENTS * 8.0  # 40 cm: a quarter is 10 cm exactly
    assert make_config({"segment_length": 8.0, "gamma": D.MAX_GAMMA_FRACTION * length}, {}).gamma == 10.0
    refused("gamma", make_config, {"segment_length": 8.0, "gamma": 10.5}, {})
    with pytest.raises(ConfigError) as tiny:  # the robot made too short for the default gamma: the line says how
        make_config({"segment_length": 1e-300}, {})
    assert f"({D.SEGMENTS * 1e-300:g} cm: {D.SEGMENTS} segments of segment_length 1e-300 cm)" in str(tiny.value)


def test_a_run_has_between_one_and_max_ticks_steps() -> None:
    one = {"segments": 1, "segment_length": 10.0, "shape": "free", "dt": 1.0}
    refused("duration", make_config, {**one, "duration": 0.4}, {})  # rounds to 0 steps
    assert make_config({**one, "duration": float(D.MAX_TICKS)}, {}).ticks == D.MAX_TICKS
    refused("duration", make_config, {**one, "duration": float(D.MAX_TICKS) + 1.0}, {})


def test_faults_are_a_list_of_strings() -> None:
    refused("faults", validate, RunConfig(faults=[1]))  # type: ignore[list-item]


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_scenario_s_faults_tables_hold_one_spec_and_target_and_trajectory_exclude_each_other(tmp_path: Path) -> None:
    bad = write(tmp_path, "x.toml", '[[faults]]\nspec = "kill:seg1@1s"\nat = 3\n')
    assert "one string 'spec'" in refused(f"scenario {bad}", load_scenario, bad)
    both = write(tmp_path, "y.toml", 'target = [1.0, 2.0]\ntrajectory = "asu"\n')
    assert "give one, not both" in refused(f"scenario {both}", load_scenario, both)


def test_a_scenario_is_named_for_its_file_unless_it_names_itself_or_its_file_is_no_run_name(tmp_path: Path) -> None:
    assert load_scenario(write(tmp_path, "bend3.toml", ""))[0]["name"] == "bend3"
    assert load_scenario(write(tmp_path, "other.toml", 'name = "mine"\n'))[0]["name"] == "mine"
    assert "name" not in load_scenario(write(tmp_path, "_odd.toml", ""))[0]  # RunConfig's default then


def test_a_bool_is_neither_an_int_nor_a_float_in_a_scenario(tmp_path: Path) -> None:
    for key in ("segments", "gamma"):
        path = write(tmp_path, f"{key}.toml", f"{key} = true\n")
        assert f"{key}: expected" in (msg := refused(f"scenario {path}", load_scenario, path)) and "got bool" in msg


def test_auto_is_any_case_and_spacing() -> None:
    assert C.is_auto(" Auto ") and C.is_auto("AUTO") and not C.is_auto("autox") and not C.is_auto(1.0)


def test_a_flag_s_target_replaces_the_scenario_s_trajectory() -> None:
    cfg = make_config({"trajectory": "asu"}, {"target": [10.0, 20.0]})
    assert cfg.trajectory is None and cfg.target == [10.0, 20.0, 0.0]


def test_a_realtime_run_steps_time_scale_over_rate() -> None:
    """dt is one period of simulated time; a dt given that is not it is refused, naming dt."""
    assert make_config({}, {"mode": "realtime", "rate": 50.0, "time_scale": 0.5}).dt == 0.01
    refused("dt", make_config, {"dt": 0.02}, {"mode": "realtime", "rate": 50.0, "time_scale": 0.5})
    ok = make_config({"segments": 1, "segment_length": 10.0, "shape": "free", "gain": 0.1, "duration": 100.0},
                     {"mode": "realtime", "rate": 0.1, "time_scale": 1.0})
    assert ok.dt == D.MAX_DT  # exactly the largest step


def test_auto_gain_is_the_margin_of_the_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(C, "gain_limits", lambda cfg, base_dir: SimpleNamespace(gain=2.0))
    assert C.auto_gain(RunConfig(), None) == D.GAIN_MARGIN * 2.0


def test_a_distributed_run_s_limits_are_inclusive_and_it_runs_the_consensus_law() -> None:
    assert check_distributed(RunConfig(segments=D.MAX_DISTRIBUTED_SEGMENTS)).segments == D.MAX_DISTRIBUTED_SEGMENTS
    refused("segments", check_distributed, RunConfig(segments=D.MAX_DISTRIBUTED_SEGMENTS + 1))
    assert check_distributed(RunConfig(mode="realtime", rate=D.MAX_REALTIME_RATE)).rate == D.MAX_REALTIME_RATE
    refused("rate", check_distributed, RunConfig(mode="realtime", rate=D.MAX_REALTIME_RATE * 1.5))
    refused("controller", check_distributed, RunConfig(controller="centralized"))


@pytest.mark.parametrize("toml", sorted((Path(__file__).resolve().parents[3] / "robots").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_a_run_directory_keeps_the_robot_description_it_drives_its_name_included(toml: Path, tmp_path: Path) -> None:
    """robot.json in a run directory (what the plant reads) is the description the run was given, read back the
    same, its ``name`` too: a scenario's ``robot`` file and ``--robot-file`` alike; a scenario cannot set the name."""
    import json

    from concord.launch.launcher import Launch, Launcher
    from plant.robot import from_mapping
    from plant.robot_file import load as load_robot

    given = load_robot(toml)
    assert given.name  # every shipped description names itself
    for scenario, overrides in (({"robot": str(toml)}, {}), ({}, {"robot": str(toml)})):
        cfg = make_config(scenario, overrides)
        launcher = Launcher(cfg, cfg.waypoints(), Launch(run_dir=tmp_path, record=None))
        kept = json.loads(launcher.write_robot().read_text())
        assert kept["name"] == given.name and from_mapping(kept) == given
    (tmp_path / "s.toml").write_text('robot_name = "x"\n')
    assert "set by a robot description" in refused(f"scenario {tmp_path / 's.toml'}", load_scenario,
                                                   tmp_path / "s.toml")
