"""Profiles at library level: the shipped ones, precedence of the layers, and the one-line errors.

Every error test asserts that the message names where the problem is (the file, or the --set/option
text), the key, and where it applies the offending value.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from hilctl.controllers import PRESETS
from hilctl.errors import ProfileError
from hilctl.experiment import Experiment
from hilctl.profile import Profile, load_profile, shipped_profiles

PAPER_CONTROLLERS = ["nftsmc", "e-nftsmc", "e-e-nftsmc"]


@pytest.fixture(autouse=True)
def _isolated_cwd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # find_profile looks in ./profiles first: run from an empty directory so names resolve to the
    # profiles hilctl ships, whatever the directory pytest was started from.
    monkeypatch.chdir(tmp_path)


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def profile_error(*args, **kwargs) -> str:
    with pytest.raises(ProfileError) as info:
        load_profile(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message, f"not one line: {message!r}"
    return message


# --- the shipped profiles -------------------------------------------------------------------------


def test_shipped_profiles_are_found():
    shipped = shipped_profiles()
    assert {"sim", "paper"} <= set(shipped)
    assert all(path.is_file() for path in shipped.values())


def test_sim_profile_loads():
    lp = load_profile("sim")
    p = lp.profile
    assert lp.source.name == "sim.yaml"
    assert lp.overridden == {}
    assert p.description
    assert p.rate_hz == 1000
    assert p.duration_s == 10
    assert p.seed == 1
    assert p.controllers == ["e-e-nftsmc"]
    assert p.robot.urdf == "ur5"
    assert p.robot.armature == [0.4, 0.4, 0.2, 0.05, 0.05, 0.05]
    assert p.plant.uncertainty.mass_scale == 1.2
    assert p.plant.noise_std == 1.0e-4
    assert p.disturbance.kind == "paper"
    assert p.observer.kind == "auto"
    assert p.observer.kalman.omega0 == 100.0


def test_paper_extends_sim():
    sim, paper = load_profile("sim").profile, load_profile("paper").profile
    assert paper.controllers == PAPER_CONTROLLERS
    assert paper.description and paper.description != sim.description
    # Everything but the description and the list of strategies comes from sim.
    for section in ("robot", "plant", "disturbance", "trajectory", "observer", "controller", "safety", "log"):
        assert getattr(paper, section) == getattr(sim, section), section
    for key in ("rate_hz", "duration_s", "seed", "transient_s"):
        assert getattr(paper, key) == getattr(sim, key), key


def test_paper_keeps_sim_gains():
    sim, paper = load_profile("sim").profile, load_profile("paper").profile
    assert paper.controller.model_dump() == sim.controller.model_dump()
    assert paper.controller.surface.r1 == 1.8 and paper.controller.surface.r2 == 1.4
    assert paper.controller.reaching.k == 10.0
    assert paper.plant.model_dump() == sim.plant.model_dump()


@pytest.mark.parametrize("controller, observer", [
    ("nftsmc", "none"), ("e-nftsmc", "eso"), ("e-e-nftsmc", "ekf-eso"), ("ctc-pd", "none"),
])
def test_observer_auto_resolves_per_preset(controller, observer):
    p = load_profile("paper").profile
    assert p.observer.kind == "auto"
    assert p.observer_for(controller) == observer == PRESETS[controller].observer


def test_observer_explicit_kind_wins_over_the_preset():
    p = load_profile("paper", ["observer.kind=kf-eso"]).profile
    assert [p.observer_for(c) for c in PRESETS] == ["kf-eso"] * len(PRESETS)


def test_empty_profile_is_all_defaults(tmp_path):
    lp = load_profile(str(write(tmp_path, "empty.yaml", "")))
    assert lp.profile == Profile()


# --- precedence: defaults < YAML < --set < options ------------------------------------------------


def test_yaml_overrides_defaults_and_keeps_the_rest(tmp_path):
    path = write(tmp_path, "p.yaml", "seed: 3\ncontroller:\n  surface:\n    p1: 0.7\n")
    p = load_profile(str(path)).profile
    assert p.seed == 3  # default 0
    assert p.controller.surface.p1 == 0.7
    assert p.controller.surface.r1 == Profile().controller.surface.r1  # sibling keeps its default
    assert p.rate_hz == Profile().rate_hz
    assert p.controllers == Profile().controllers


def test_set_overrides_yaml(tmp_path):
    path = write(tmp_path, "p.yaml", "seed: 3\nrate_hz: 500\n")
    lp = load_profile(str(path), ["seed=5", "controller.surface.p1=0.9"])
    assert lp.profile.seed == 5
    assert lp.profile.rate_hz == 500  # not overridden: the YAML's
    assert lp.profile.controller.surface.p1 == 0.9
    assert lp.overridden == {"seed": "--set seed=5", "controller.surface.p1": "--set controller.surface.p1=0.9"}


def test_set_values_parse_as_yaml():
    p = load_profile("sim", ["plant.q0=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]", "safety.torque_limit=null",
                             "safety.torque_rate_limit=1e4", "description=hello world"]).profile
    assert p.plant.q0 == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    assert p.safety.torque_limit is None
    assert p.safety.torque_rate_limit == 1e4
    assert p.description == "hello world"


def test_later_set_wins():
    assert load_profile("sim", ["seed=4", "seed=6"]).profile.seed == 6


def test_options_override_set(tmp_path):
    path = write(tmp_path, "p.yaml", "seed: 3\nduration_s: 4\n")
    options = {"seed": ("--seed 7", 7), "duration_s": ("--duration 0.5", 0.5), "controllers": ("--controller", None)}
    lp = load_profile(str(path), ["seed=5", "duration_s=2"], options)
    assert lp.profile.seed == 7
    assert lp.profile.duration_s == 0.5
    assert lp.profile.controllers == Profile().controllers  # None: the option was not given
    assert lp.overridden["seed"] == "--seed 7"
    assert "controllers" not in lp.overridden


def test_option_not_given_leaves_set_in_place():
    lp = load_profile("sim", ["seed=5"], {"seed": ("--seed None", None)})
    assert lp.profile.seed == 5
    assert lp.overridden == {"seed": "--set seed=5"}


def test_full_precedence_chain(tmp_path):
    path = write(tmp_path, "p.yaml", "seed: 3\n")
    assert load_profile(str(path)).profile.seed == 3
    assert load_profile(str(path), ["seed=5"]).profile.seed == 5
    assert load_profile(str(path), ["seed=5"], {"seed": ("--seed 7", 7)}).profile.seed == 7
    assert Profile().seed == 0


def test_child_profile_overrides_its_base(tmp_path):
    write(tmp_path, "base.yaml", "seed: 3\nrate_hz: 500\ncontroller:\n  surface: {p1: 0.7, p2: 0.06}\n")
    child = write(tmp_path, "child.yaml", "extends: base\nseed: 4\ncontroller:\n  surface: {p1: 0.8}\n")
    p = load_profile(str(child)).profile
    assert p.seed == 4
    assert p.rate_hz == 500
    assert p.controller.surface.p1 == 0.8
    assert p.controller.surface.p2 == 0.06  # nested sections merge key by key


# --- errors ---------------------------------------------------------------------------------------


def test_malformed_yaml_names_file_and_line(tmp_path):
    path = write(tmp_path, "bad.yaml", "description: x\nseed: 1\nrate_hz: 1000: 5\n")
    msg = profile_error(str(path))
    assert f"{path}:3:" in msg
    assert "malformed YAML" in msg


def test_malformed_yaml_unclosed_list(tmp_path):
    path = write(tmp_path, "bad.yaml", "seed: 1\ncontrollers: [nftsmc\n")
    msg = profile_error(str(path))
    assert msg.startswith(f"{path}:")
    assert "malformed YAML" in msg


def test_unknown_top_level_key(tmp_path):
    path = write(tmp_path, "p.yaml", "seed: 1\nbogus_key: 1\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "bogus_key" in msg
    assert "unknown key" in msg


def test_unknown_nested_key(tmp_path):
    path = write(tmp_path, "p.yaml", "controller:\n  reaching:\n    gain_rat: 5\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "controller.reaching.gain_rat" in msg
    assert "unknown key" in msg


def test_unknown_key_in_extended_profile_is_reported(tmp_path):
    write(tmp_path, "base.yaml", "bogus_key: 1\n")
    child = write(tmp_path, "child.yaml", "extends: base\n")
    msg = profile_error(str(child))
    assert "bogus_key" in msg and "unknown key" in msg


def test_wrong_type(tmp_path):
    path = write(tmp_path, "p.yaml", "rate_hz: fast\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "rate_hz" in msg
    assert "'fast'" in msg
    assert "number" in msg


def test_wrong_type_section_given_a_scalar(tmp_path):
    path = write(tmp_path, "p.yaml", "controller: 5\n")
    msg = profile_error(str(path))
    assert str(path) in msg and "controller" in msg and "5" in msg


@pytest.mark.parametrize("text, key, value", [
    ("rate_hz: 0\n", "rate_hz", "0"),
    ("duration_s: -1\n", "duration_s", "-1"),
    ("seed: -3\n", "seed", "-3"),
    ("controller:\n  reaching:\n    eta: 1.5\n", "controller.reaching.eta", "1.5"),
    ("plant:\n  substeps: 0\n", "plant.substeps", "0"),
    ("observer:\n  eso:\n    alpha1: 2\n", "observer.eso.alpha1", "2"),
])
def test_out_of_range(tmp_path, text, key, value):
    path = write(tmp_path, "p.yaml", text)
    msg = profile_error(str(path))
    assert str(path) in msg
    assert f"{key} = {value}" in msg


@pytest.mark.parametrize("surface", ["{r1: 1.2, r2: 1.4}", "{r1: 1.8, r2: 0.9}", "{r1: 1.4, r2: 1.4}"])
def test_surface_rule_r1_gt_r2_gt_1(tmp_path, surface):
    path = write(tmp_path, "p.yaml", f"controller:\n  surface: {surface}\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "controller.surface" in msg
    assert "r1 > r2 > 1" in msg
    r1, r2 = (part.split(":")[1].strip() for part in surface.strip("{}").split(","))
    assert f"r1={float(r1)}" in msg and f"r2={float(r2)}" in msg


def test_surface_rule_via_set_names_the_set():
    msg = profile_error("sim", ["controller.surface.r1=1.2"])
    assert "--set controller.surface.r1=1.2" in msg
    assert "controller.surface" in msg
    assert "r1 > r2 > 1" in msg


def test_list_element_of_wrong_type(tmp_path):
    path = write(tmp_path, "p.yaml", "controllers: [nftsmc, 42]\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "controllers[1]" in msg
    assert "42" in msg


def test_per_joint_list_element_of_wrong_type(tmp_path):
    path = write(tmp_path, "p.yaml", "plant:\n  friction:\n    viscous: [0.1, abc, 0.3, 0.1, 0.1, 0.1]\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "constrained-float" not in msg  # not a key of the profile
    assert "plant.friction.viscous[1]" in msg
    assert "'abc'" in msg


def test_set_unknown_key():
    msg = profile_error("sim", ["nope=1"])
    assert "--set nope=1" in msg
    assert "unknown key" in msg


def test_set_unknown_nested_key():
    msg = profile_error("sim", ["observer.kalman.omega=30"])
    assert "--set observer.kalman.omega=30" in msg
    assert "unknown key" in msg


def test_set_unknown_section():
    msg = profile_error("sim", ["nope.deep=1"])
    assert "--set nope.deep=1" in msg
    assert "nope" in msg and "unknown key" in msg


def test_set_through_a_scalar():
    msg = profile_error("sim", ["rate_hz.x=1"])
    assert "--set rate_hz.x=1" in msg
    assert "rate_hz" in msg
    assert "not a section" in msg


@pytest.mark.parametrize("text", ["rate_hz", "=5", ""])
def test_set_without_key_value(text):
    msg = profile_error("sim", [text])
    assert f"--set {text!r}" in msg
    assert "KEY=VALUE" in msg


def test_set_out_of_range_names_the_set():
    msg = profile_error("sim", ["controller.reaching.eta=1.5"])
    assert "--set controller.reaching.eta=1.5" in msg
    assert "less than 1" in msg


def test_set_wrong_type_names_the_set():
    msg = profile_error("sim", ["seed=abc"])
    assert "--set seed=abc" in msg
    assert "integer" in msg


def test_option_out_of_range_names_the_option():
    msg = profile_error("sim", [], {"duration_s": ("--duration 0.0", 0.0)})
    assert msg.startswith("--duration 0.0:")
    assert "greater than 0" in msg


def test_unknown_controller_in_file(tmp_path):
    path = write(tmp_path, "p.yaml", "controllers: [nftsmc, nope]\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "controllers[1]" in msg
    assert "'nope'" in msg
    assert all(name in msg for name in PRESETS)


def test_unknown_controller_via_set_and_option():
    msg = profile_error("sim", ["controllers=[nope]"])
    assert "--set controllers=[nope]" in msg
    assert "e-e-nftsmc" in msg
    msg = profile_error("sim", [], {"controllers": ("--controller nope", ["nope"])})
    assert msg.startswith("--controller nope:")
    assert all(name in msg for name in PRESETS)


def test_missing_profile_file(tmp_path):
    path = tmp_path / "missing.yaml"
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "not found" in msg


def test_unknown_profile_name_lists_known_ones():
    msg = profile_error("no-such-profile")
    assert "'no-such-profile'" in msg
    assert "sim" in msg and "paper" in msg


def test_profile_that_is_a_list(tmp_path):
    path = write(tmp_path, "list.yaml", "- seed: 1\n- rate_hz: 2\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "mapping" in msg
    assert "list" in msg


def test_profile_that_is_a_scalar(tmp_path):
    path = write(tmp_path, "scalar.yaml", "just text\n")
    msg = profile_error(str(path))
    assert str(path) in msg and "mapping" in msg


def test_extends_loop_between_two_files(tmp_path):
    a = write(tmp_path, "a.yaml", "extends: b\nseed: 1\n")
    b = write(tmp_path, "b.yaml", "extends: a\nseed: 2\n")
    msg = profile_error(str(a))
    assert str(a) in msg or str(b) in msg
    assert "extends" in msg
    assert "'a'" in msg or "'b'" in msg
    assert "loop" in msg


def test_extends_itself(tmp_path):
    path = write(tmp_path, "self.yaml", "extends: self\n")
    msg = profile_error(str(path))
    assert str(path) in msg and "extends = 'self'" in msg and "loop" in msg


def test_extends_not_a_name(tmp_path):
    path = write(tmp_path, "p.yaml", "extends: 3\n")
    msg = profile_error(str(path))
    assert str(path) in msg and "extends = 3" in msg


def test_extends_unknown_profile(tmp_path):
    path = write(tmp_path, "p.yaml", "extends: no-such-base\n")
    msg = profile_error(str(path))
    assert "'no-such-base'" in msg


# --- errors found when the experiment is built ----------------------------------------------------


def test_per_joint_list_of_wrong_length_via_set():
    lp = load_profile("sim", ["robot.armature=[1,2]"])  # valid as a profile: the joint count is the robot's
    with pytest.raises(ProfileError) as info:
        Experiment(lp, "e-e-nftsmc")
    msg = str(info.value)
    assert msg.startswith("--set robot.armature=[1,2]:")
    assert "2 values" in msg and "6 joints" in msg


@pytest.mark.parametrize("key", ["plant.friction.viscous", "trajectory.amplitude", "controller.ctc.kp"])
def test_per_joint_list_of_wrong_length_in_file(tmp_path, key):
    section, *middle, leaf = key.split(".")
    text = f"extends: sim\ncontrollers: [ctc-pd]\n{section}:\n"
    indent = "  "
    for part in middle:
        text += f"{indent}{part}:\n"
        indent += "  "
    text += f"{indent}{leaf}: [1.0, 2.0, 3.0]\n"
    path = write(tmp_path, "p.yaml", text)
    lp = load_profile(str(path))
    with pytest.raises(ProfileError) as info:
        Experiment(lp, "ctc-pd")
    msg = str(info.value)
    assert msg.startswith(f"{path}: {key}:")
    assert "3 values" in msg and "6 joints" in msg


def test_experiment_builds_from_the_shipped_profiles():
    for name in ("sim", "paper"):
        lp = load_profile(name, ["duration_s=0.01"])
        for controller in lp.profile.controllers:
            exp = Experiment(lp, controller)
            assert exp.n_cycles == 10
            assert exp.observer_kind == PRESETS[controller].observer


def test_every_observer_a_profile_may_name_is_built_and_no_other():
    """The registry and the profile's schema name the same observers ("auto" is the controller preset's);
    each is built as the observer it names, and an unknown kind is an error, not a KF-ESO."""
    import typing

    from hilctl.builders import OBSERVERS, load_robot, make_observer

    kinds = typing.get_args(Profile.model_fields["observer"].annotation.model_fields["kind"].annotation)
    assert set(kinds) == {"auto", *OBSERVERS}
    lp = load_profile("sim")
    robot = load_robot(lp)
    built = {kind: make_observer(kind, lp.profile, robot, 1e-3) for kind in OBSERVERS}
    assert {kind: o.name for kind, o in built.items()} == {kind: kind for kind in OBSERVERS}
    with pytest.raises(ProfileError, match="observer 'nope': unknown; expected one of none, eso, ekf-eso, kf-eso"):
        make_observer("nope", lp.profile, robot, 1e-3)
