"""hilctl.rigidbody and hilctl.rigidbody_derivatives against Pinocchio: mass matrix, RNEA, ABA and the ABA
derivatives the EKF-ESO uses, on random states of both shipped arms (nominal, a scaled true copy, the bare
URDF), an arm with unaligned revolute axes, and the models they refuse (which fall back to Pinocchio)."""

import numpy as np
import pinocchio as pin
import pytest

from hilctl import rigidbody as rb
from hilctl.model import build_robot, load_urdf, urdf_path
from hilctl.rigidbody_derivatives import aba_derivatives


def _arms():
    for name in ("ur5", "arm6_dm"):
        model = load_urdf(urdf_path(name))
        robot = build_robot(model, urdf_path(name), armature=np.linspace(0.05, 0.4, model.nv), mass_scale=1.3,
                            inertia_scale=0.8)
        yield pytest.param(robot.nominal, id=f"{name}-nominal")
        yield pytest.param(robot.true, id=f"{name}-true")
        yield pytest.param(model, id=f"{name}-urdf")  # no armature


ARMS = list(_arms())


def states(model, count=25, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        q = rng.uniform(-np.pi, np.pi, model.nv)
        v = rng.normal(0.0, 2.0, model.nv)
        a = rng.normal(0.0, 5.0, model.nv)
        tau = rng.normal(0.0, 20.0, model.nv)
        yield q, v, a, tau


def close(actual, expected, scale=1.0):
    """Equal to what rounding allows: 1e-10 relative to the larger of the quantity's size and `scale`."""
    np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-10 * max(scale, float(np.max(np.abs(expected)))))


@pytest.mark.parametrize("model", ARMS)
def test_rnea_crba_and_aba_equal_pinocchios(model):
    chain, data = rb.SerialChain.of(model), model.createData()
    n = model.nv
    for q, v, a, tau in states(model):
        out = np.zeros(n)
        rb.rnea(chain.links, chain.base_acc, q, v, a, out)
        close(out, pin.rnea(model, data, q, v, a))
        M = np.zeros((n, n))
        rb.crba(chain.links, q, M)
        expected = pin.crba(model, data, q)
        close(M, np.triu(expected) + np.triu(expected, 1).T)
        rb.aba(chain.links, chain.base_acc, q, v, tau, out)
        close(out, pin.aba(model, data, q, v, tau))
        weightless = chain.weightless()
        rb.rnea(weightless.links, weightless.base_acc, q, np.zeros(n), a, out)
        close(out, M @ a)


@pytest.mark.parametrize("model", ARMS)
def test_aba_derivatives_equal_pinocchios(model):
    chain, data = rb.SerialChain.of(model), model.createData()
    n = model.nv
    qdd, dq, dv, minv = np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for q, v, _, tau in states(model, seed=1):
        aba_derivatives(chain.links, chain.base_acc, q, v, tau, qdd, dq, dv, minv)
        pin.computeABADerivatives(model, data, q, v, tau)
        close(qdd, data.ddq)
        close(dq, data.ddq_dq, scale=float(np.max(np.abs(data.ddq))))
        close(dv, data.ddq_dv, scale=float(np.max(np.abs(data.ddq))))
        close(minv, data.Minv)


@pytest.mark.parametrize("model", ARMS)
def test_the_abas_torque_part_on_one_articulation_gives_each_torque_the_whole_abas_result(model):
    """aba_at at (q, q̇) under one torque, then articulate=False under two more on the same workspace: each
    q̈ bit for bit what the whole ABA gives for that torque (the simulated arm evaluates a period's first
    instant so twice)."""
    chain = rb.SerialChain.of(model)
    n = model.nv
    for q, v, _, tau in states(model, seed=2):
        Xs, ws = np.zeros((n, 6, 6)), rb.aba_workspace(n)
        rb.forward_kinematics(chain.links, q, Xs)
        first = np.zeros(n)
        rb.aba_at(chain.links, chain.base_acc, Xs, v, tau, first, ws, True)
        for torque in (-0.5 * tau, tau):
            again, whole = np.zeros(n), np.zeros(n)
            rb.aba_at(chain.links, chain.base_acc, Xs, v, torque, again, ws, False)
            rb.aba(chain.links, chain.base_acc, q, v, torque, whole)
            assert np.array_equal(again, whole)
        assert np.array_equal(first, again)


def test_same_kinematics_tells_a_mass_change_from_a_placement_change():
    model = load_urdf(urdf_path("ur5"))
    robot = build_robot(model, urdf_path("ur5"), armature=np.full(model.nv, 0.1), mass_scale=1.3, inertia_scale=0.8)
    nominal, true = rb.SerialChain.of(robot.nominal).links, rb.SerialChain.of(robot.true).links
    assert not np.array_equal(nominal, true) and rb.same_kinematics(nominal, true)
    moved = nominal.copy()
    moved[2, rb.P0] += 1e-12
    assert not rb.same_kinematics(nominal, moved)
    assert not rb.same_kinematics(nominal, nominal[:-1])


def test_a_zero_velocity_derivative_is_zero_and_the_q_derivative_matches_a_finite_difference():
    """A check that does not lean on Pinocchio's derivatives: central differences of Pinocchio's ABA."""
    model = load_urdf(urdf_path("ur5"))
    chain, data = rb.SerialChain.of(model), model.createData()
    n, h = model.nv, 1e-6
    q, v, _, tau = next(states(model, count=1, seed=3))
    qdd, dq, dv, minv = np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    aba_derivatives(chain.links, chain.base_acc, q, v, tau, qdd, dq, dv, minv)
    for j in range(n):
        e = np.eye(n)[j] * h
        fd_q = (pin.aba(model, data, q + e, v, tau) - pin.aba(model, data, q - e, v, tau)) / (2 * h)
        fd_v = (pin.aba(model, data, q, v + e, tau) - pin.aba(model, data, q, v - e, tau)) / (2 * h)
        np.testing.assert_allclose(dq[:, j], fd_q, atol=1e-5 * max(1.0, np.abs(fd_q).max()))
        np.testing.assert_allclose(dv[:, j], fd_v, atol=1e-5 * max(1.0, np.abs(fd_v).max()))


INERTIAL = '<inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>'
LIMIT = '<limit lower="-3" upper="3" effort="10" velocity="3"/>'
BRANCHED = f"""<robot name="y">
  <link name="base"/>
  <link name="a">{INERTIAL}</link>
  <link name="b">{INERTIAL}</link>
  <link name="c">{INERTIAL}</link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/>{LIMIT}</joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0.1 0 0"/><axis xyz="0 1 0"/>
    {LIMIT}</joint>
  <joint name="j3" type="{{third}}"><parent link="{{parent}}"/><child link="c"/><origin xyz="0 0.1 0"/>
    <axis xyz="1 0 0"/>{LIMIT}</joint>
</robot>"""


@pytest.mark.parametrize(("third", "parent", "why"), [("revolute", "a", "branched tree"),
                                                      ("prismatic", "b", "JointModelP")])
def test_a_branch_or_a_prismatic_joint_is_refused_by_name(tmp_path, third, parent, why):
    path = tmp_path / "m.urdf"
    path.write_text(BRANCHED.format(third=third, parent=parent))
    model = load_urdf(path)
    with pytest.raises(rb.UnsupportedModel, match=why):
        rb.SerialChain.of(model)


def test_an_unaligned_revolute_axis_is_handled():
    path_model = load_urdf(urdf_path("ur5"))
    model = pin.Model()
    parent = 0
    rng = np.random.default_rng(5)
    for i in range(1, path_model.njoints):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        parent = model.addJoint(parent, pin.JointModelRevoluteUnaligned(axis), path_model.jointPlacements[i],
                                f"j{i}")
        model.appendBodyToJoint(parent, path_model.inertias[i], pin.SE3.Identity())
    model.armature = np.full(model.nv, 0.1)
    chain, data = rb.SerialChain.of(model), model.createData()
    n = model.nv
    out = np.zeros(n)
    qdd, dq, dv, minv = np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for q, v, a, tau in states(model, count=10, seed=6):
        rb.rnea(chain.links, chain.base_acc, q, v, a, out)
        close(out, pin.rnea(model, data, q, v, a))
        aba_derivatives(chain.links, chain.base_acc, q, v, tau, qdd, dq, dv, minv)
        pin.computeABADerivatives(model, data, q, v, tau)
        close(qdd, data.ddq)
        close(dq, data.ddq_dq, scale=float(np.max(np.abs(data.ddq))))
        close(dv, data.ddq_dv, scale=float(np.max(np.abs(data.ddq))))


def test_a_refused_model_runs_on_pinocchio_as_before(tmp_path):
    """The fallback: a prismatic joint (or a branch) is refused by name, and the plant, the observers'
    dynamics and the controllers use Pinocchio's algorithms for it."""
    from hilctl.controllers import ComputedTorquePD
    from hilctl.disturbance import Disturbance
    from hilctl.observers import EkfEso, NominalDynamics
    from hilctl.plants.sim import SimPlant

    path = tmp_path / "m.urdf"
    path.write_text(BRANCHED.format(third="prismatic", parent="b"))
    model = load_urdf(path)
    robot = build_robot(model, path, armature=np.full(model.nv, 0.01), mass_scale=1.2)
    n = model.nv
    plant = SimPlant(robot, 1e-3, 1, Disturbance("none", n), np.zeros(n), np.zeros(n), 0.05, 0.0, 0.0,
                     np.random.default_rng(0), np.zeros(n), np.zeros(n))
    assert not plant.compiled and "JointModelP" in plant.dynamics
    y = plant.exchange(np.zeros(n))
    qdd = pin.aba(robot.true, robot.true.createData(), np.zeros(n), np.zeros(n), np.zeros(n))
    np.testing.assert_allclose(y, 0.5 * qdd * 1e-6, atol=1e-12)
    dyn = NominalDynamics(robot.nominal)
    assert dyn.chain is None and EkfEso(dyn, 1e-3, 40.0, 1e-4).chain is None
    assert ComputedTorquePD(robot.nominal, np.ones(n), np.ones(n)).chain is None
    with pytest.raises(rb.UnsupportedModel, match="JointModelP"):
        SimPlant(robot, 1e-3, 1, Disturbance("none", n), np.zeros(n), np.zeros(n), 0.05, 0.0, 0.0,
                 np.random.default_rng(0), np.zeros(n), np.zeros(n), compiled=True)


_FUSED_AT_ENABLE = """
import sys
from hilctl import controllers, observers, safety, stats, trajectory
from hilctl.experiment import Experiment
from hilctl.plants import sim
from hilctl.plants.can import CanPlant
from hilctl.profile import load_profile

kernels = (observers.ekf_eso_update, controllers.nftsmc_torque, safety.first_violation, safety.shape_torque,
           trajectory.sample_sine, stats.accumulate)
if sys.argv[1] == "sim":
    kernels += (sim.rk4_periods, sim.sim_truth)
for plant in (sim.SimPlant, CanPlant):
    def start_and_look(self, start=plant.start):
        print("uncompiled at enable:", [k.__name__ for k in kernels if not k.signatures])
        return start(self)
    plant.start = start_and_look
lp = load_profile(sys.argv[1], [f"log.dir={sys.argv[2]}", "duration_s=0.05"])
Experiment(lp, "e-e-nftsmc", emulate="lockstep" if sys.argv[1] != "sim" else False).run()
"""


@pytest.mark.parametrize("profile", ["sim", "canbus"])
def test_the_compiled_cycle_is_loaded_before_the_first_enable(tmp_path, profile):
    """tests/test_robustness.py's check, for the kernels a cycle calls on a compiled chain: the EKF-ESO's and
    the law's with their dynamics inside, and the simulated arm's. On a chain, ekf_step and nftsmc_command
    run only inside those, so their own dispatchers stay empty when the fused kernels load from the cache."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _FUSED_AT_ENABLE, profile, str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "uncompiled at enable: []" in proc.stdout, proc.stdout
