"""Profiles at library level: the shipped ones, precedence of the layers, and the one-line errors.

Every error test asserts that the message names where the problem is (the file, or the --set/option
text), the key, and where it applies the offending value.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from hilctl.errors import ProfileError
from hilctl.experiment import Experiment
from hilctl.profile import Profile, load_profile, shipped_profiles
from hilctl.registry import CONTROLLERS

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
    assert p.observer_for(controller) == observer == CONTROLLERS[controller].observer


def test_observer_explicit_kind_wins_over_the_preset():
    p = load_profile("paper", ["observer.kind=kf-eso"]).profile
    assert [p.observer_for(c) for c in CONTROLLERS] == ["kf-eso"] * len(CONTROLLERS)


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


# A file with one mistake: the message names the file and says what is wrong, and where in the file.
# (The file's own name matters where it extends itself.)
@pytest.mark.parametrize("name, text, parts", [
    pytest.param("p.yaml", "seed: 1\nbogus_key: 1\n", ["bogus_key", "unknown key"], id="unknown-top-level-key"),
    pytest.param("p.yaml", "controller:\n  reaching:\n    gain_rat: 5\n",
                 ["controller.reaching.gain_rat", "unknown key"], id="unknown-nested-key"),
    pytest.param("p.yaml", "rate_hz: fast\n", ["rate_hz", "'fast'", "number"], id="wrong-type"),
    pytest.param("p.yaml", "controller: 5\n", ["controller", "5"], id="section-given-a-scalar"),
    pytest.param("p.yaml", "controllers: [nftsmc, 42]\n", ["controllers[1]", "42"], id="list-element-of-wrong-type"),
    pytest.param("list.yaml", "- seed: 1\n- rate_hz: 2\n", ["mapping", "list"], id="profile-that-is-a-list"),
    pytest.param("scalar.yaml", "just text\n", ["mapping"], id="profile-that-is-a-scalar"),
    pytest.param("self.yaml", "extends: self\n", ["extends = 'self'", "loop"], id="extends-itself"),
    pytest.param("p.yaml", "extends: 3\n", ["extends = 3"], id="extends-not-a-name"),
])
def test_a_mistake_in_a_file_is_named_with_the_file(tmp_path, name, text, parts):
    path = write(tmp_path, name, text)
    msg = profile_error(str(path))
    assert str(path) in msg
    for part in parts:
        assert part in msg, (part, msg)


def test_unknown_key_in_extended_profile_is_reported(tmp_path):
    write(tmp_path, "base.yaml", "bogus_key: 1\n")
    child = write(tmp_path, "child.yaml", "extends: base\n")
    msg = profile_error(str(child))
    assert "bogus_key" in msg and "unknown key" in msg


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


def test_per_joint_list_element_of_wrong_type(tmp_path):
    path = write(tmp_path, "p.yaml", "plant:\n  friction:\n    viscous: [0.1, abc, 0.3, 0.1, 0.1, 0.1]\n")
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "constrained-float" not in msg  # not a key of the profile
    assert "plant.friction.viscous[1]" in msg
    assert "'abc'" in msg


# A --set with one mistake: the message quotes the --set and says what is wrong.
@pytest.mark.parametrize("setting, parts", [
    pytest.param("nope=1", ["unknown key"], id="unknown-key"),
    pytest.param("observer.kalman.omega=30", ["unknown key"], id="unknown-nested-key"),
    pytest.param("nope.deep=1", ["nope", "unknown key"], id="unknown-section"),
    pytest.param("rate_hz.x=1", ["rate_hz", "not a section"], id="through-a-scalar"),
    pytest.param("controller.reaching.eta=1.5", ["less than 1"], id="out-of-range"),
    pytest.param("seed=abc", ["integer"], id="wrong-type"),
    pytest.param("controller.surface.r1=1.2", ["controller.surface", "r1 > r2 > 1"], id="surface-rule"),
])
def test_a_mistake_in_a_set_is_named_with_the_set(setting, parts):
    msg = profile_error("sim", [setting])
    assert f"--set {setting}" in msg
    for part in parts:
        assert part in msg, (part, msg)


@pytest.mark.parametrize("text", ["rate_hz", "=5", ""])
def test_set_without_key_value(text):
    msg = profile_error("sim", [text])
    assert f"--set {text!r}" in msg
    assert "KEY=VALUE" in msg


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
    assert all(name in msg for name in CONTROLLERS)


def test_unknown_controller_via_set_and_option():
    msg = profile_error("sim", ["controllers=[nope]"])
    assert "--set controllers=[nope]" in msg
    assert "e-e-nftsmc" in msg
    msg = profile_error("sim", [], {"controllers": ("--controller nope", ["nope"])})
    assert msg.startswith("--controller nope:")
    assert all(name in msg for name in CONTROLLERS)


def test_missing_profile_file(tmp_path):
    path = tmp_path / "missing.yaml"
    msg = profile_error(str(path))
    assert str(path) in msg
    assert "not found" in msg


def test_unknown_profile_name_lists_known_ones():
    msg = profile_error("no-such-profile")
    assert "'no-such-profile'" in msg
    assert "sim" in msg and "paper" in msg


def test_extends_loop_between_two_files(tmp_path):
    a = write(tmp_path, "a.yaml", "extends: b\nseed: 1\n")
    b = write(tmp_path, "b.yaml", "extends: a\nseed: 2\n")
    msg = profile_error(str(a))
    assert str(a) in msg or str(b) in msg
    assert "extends" in msg
    assert "'a'" in msg or "'b'" in msg
    assert "loop" in msg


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
            assert exp.observer_kind == CONTROLLERS[controller].observer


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


def test_every_strategy_a_profile_may_name_is_built_and_no_other():
    """Each strategy of the registry is built as the controller it names, its observer is one a profile may
    name, and an unknown name is an error, never another strategy's controller."""
    from hilctl.builders import OBSERVERS, load_robot, make_controller
    from hilctl.controllers import ClassicReaching, ComputedTorquePD, ImprovedReaching

    lp = load_profile("sim")
    robot = load_robot(lp)
    built = {name: make_controller(name, lp, robot) for name in CONTROLLERS}
    assert {name: c.name for name, c in built.items()} == {name: name for name in CONTROLLERS}
    assert {s.observer for s in CONTROLLERS.values()} <= set(OBSERVERS)
    assert isinstance(built["ctc-pd"], ComputedTorquePD)
    assert isinstance(built["nftsmc"].reaching, ClassicReaching)
    assert all(isinstance(built[name].reaching, ImprovedReaching) for name in ("e-nftsmc", "e-e-nftsmc"))
    with pytest.raises(ProfileError, match="controller 'nope': unknown; expected one of nftsmc, e-nftsmc, "
                                           "e-e-nftsmc, ctc-pd"):
        make_controller("nope", lp, robot)


def test_an_unknown_plant_kind_is_a_profile_error_never_a_simulation(tmp_path):
    """plant.kind takes its names from the registry of plant kinds, in a file and on --set; a kind the
    registry does not have (a profile that got past validation) is refused before a run is built."""
    import typing

    from hilctl.plants import PLANT_KINDS, plant_kind

    kinds = typing.get_args(Profile.model_fields["plant"].annotation.model_fields["kind"].annotation)
    assert set(kinds) == set(PLANT_KINDS) == {"sim", "can"}
    path = write(tmp_path, "hil.yaml", "plant:\n  kind: hil\n")
    assert profile_error(str(path)) == f"{path}: plant.kind = 'hil': Input should be 'sim' or 'can'"
    assert profile_error("sim", ["plant.kind=hil"]) == "--set plant.kind=hil: Input should be 'sim' or 'can'"
    lp = load_profile("sim", ["duration_s=0.01"])
    unknown = lp.model_copy(update={"profile": lp.profile.model_copy(
        update={"plant": lp.profile.plant.model_copy(update={"kind": "hil"})})})
    with pytest.raises(ProfileError, match=r"plant\.kind: unknown plant kind 'hil'; expected one of sim, can"):
        plant_kind(unknown)
    with pytest.raises(ProfileError, match="unknown plant kind 'hil'"):
        Experiment(unknown, "e-e-nftsmc")
