"""Checks of the mesh-free UR5 URDF against UR's published DH/dynamics table.

Known answers are computed here from the published parameters (standard DH,
T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)), never copied from the model.
"""

import math
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

URDF_PATH = pathlib.Path(__file__).resolve().parents[1] / "hilctl" / "models" / "ur5.urdf"

# Universal Robots, "DH parameters for calculations of kinematics and dynamics", UR5.
D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
MASSES = np.array([3.7, 8.393, 2.33, 1.219, 1.219, 0.1879])
COM_DH = np.array(  # centre of mass of link i in DH frame i
    [
        [0.0, -0.02561, 0.00193],
        [0.2125, 0.0, 0.11336],
        [0.15, 0.0, 0.0265],
        [0.0, -0.0018, 0.01634],
        [0.0, 0.0018, 0.01634],
        [0.0, 0.0, -0.001159],
    ]
)
# Cylinder approximation stated in the URDF header: (radius, length) per link.
CYLINDERS = [(0.06, 0.15), (0.06, 0.425), (0.06, 0.39225), (0.04, 0.12), (0.04, 0.12), (0.04, 0.04)]

JOINT_NAMES = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
]
EFFORT = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
VELOCITY = 3.15
TOL = 1e-9
N_SAMPLES = 20


def dh_transform(theta, d, a, alpha):
    """Standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_frames(q):
    """World poses of DH frames 1..6 (frame 6 = flange)."""
    frames = []
    T = np.eye(4)
    for i in range(6):
        T = T @ dh_transform(q[i], D[i], A[i], ALPHA[i])
        frames.append(T.copy())
    return frames


@pytest.fixture(scope="module")
def model():
    return pin.buildModelFromUrdf(str(URDF_PATH))


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20240611)


def random_configs(rng, n=N_SAMPLES):
    return rng.uniform(-math.pi, math.pi, size=(n, 6))


def test_structure(model):
    assert model.nq == 6
    assert model.nv == 6
    assert list(model.names)[1:] == JOINT_NAMES
    for j in range(1, 7):
        assert model.joints[j].shortname() == "JointModelRZ"
    assert model.existFrame("tool0")


def test_urdf_is_mesh_free():
    root = ET.parse(URDF_PATH).getroot()
    assert root.findall(".//visual") == []
    assert root.findall(".//collision") == []
    assert root.findall(".//mesh") == []


def test_tool0_fk_matches_dh(model, rng):
    data = model.createData()
    fid = model.getFrameId("tool0")
    for q in random_configs(rng):
        pin.framesForwardKinematics(model, data, q)
        T = dh_frames(q)[-1]
        oMf = data.oMf[fid]
        np.testing.assert_allclose(oMf.translation, T[:3, 3], atol=TOL, rtol=0)
        np.testing.assert_allclose(oMf.rotation, T[:3, :3], atol=TOL, rtol=0)


def test_zero_pose_flange_position(model):
    data = model.createData()
    q = np.zeros(6)
    pin.framesForwardKinematics(model, data, q)
    p = data.oMf[model.getFrameId("tool0")].translation
    expected = np.array([A[1] + A[2], -(D[3] + D[5]), D[0] - D[4]])
    np.testing.assert_allclose(expected, [-0.81725, -0.19145, -0.005491], atol=1e-12, rtol=0)
    np.testing.assert_allclose(p, expected, atol=TOL, rtol=0)
    np.testing.assert_allclose(p, dh_frames(q)[-1][:3, 3], atol=TOL, rtol=0)


def test_link_com_matches_dh(model, rng):
    data = model.createData()
    for q in random_configs(rng):
        pin.forwardKinematics(model, data, q)
        frames = dh_frames(q)
        expected = [frames[i][:3, :3] @ COM_DH[i] + frames[i][:3, 3] for i in range(6)]
        for i in range(6):
            j = i + 1
            com_world = data.oMi[j].act(model.inertias[j].lever)
            np.testing.assert_allclose(com_world, expected[i], atol=TOL, rtol=0)
        # whole-arm centre of mass, independent of the per-link levers
        com_total = pin.centerOfMass(model, data, q)
        expected_total = (MASSES[:, None] * np.array(expected)).sum(axis=0) / MASSES.sum()
        np.testing.assert_allclose(com_total, expected_total, atol=TOL, rtol=0)


def test_masses(model):
    assert pin.computeTotalMass(model) == pytest.approx(MASSES.sum(), abs=1e-12)
    assert MASSES.sum() == pytest.approx(17.0489, abs=1e-12)
    link_masses = np.array([model.inertias[j].mass for j in range(1, 7)])
    np.testing.assert_allclose(link_masses, MASSES, atol=1e-12, rtol=0)


def test_inertia_is_stated_cylinder(model):
    # Principal moments are frame independent: {m r^2/2, m(3r^2+L^2)/12 (twice)}.
    for i, (r, length) in enumerate(CYLINDERS):
        m = MASSES[i]
        i_perp = m * (3 * r * r + length * length) / 12
        expected = sorted([m * r * r / 2, i_perp, i_perp])
        eig = np.linalg.eigvalsh(model.inertias[i + 1].inertia)
        np.testing.assert_allclose(np.sort(eig), expected, atol=1e-12, rtol=0)


def test_limits(model):
    two_pi = 2 * math.pi * np.ones(6)
    np.testing.assert_allclose(model.lowerPositionLimit, -two_pi, atol=1e-12, rtol=0)
    np.testing.assert_allclose(model.upperPositionLimit, two_pi, atol=1e-12, rtol=0)
    np.testing.assert_allclose(model.velocityLimit, VELOCITY * np.ones(6), atol=1e-12, rtol=0)
    np.testing.assert_allclose(model.effortLimit, EFFORT, atol=1e-12, rtol=0)


def test_mass_matrix_spd_and_aba_identity(model, rng):
    data = model.createData()
    for q in random_configs(rng):
        v = rng.uniform(-VELOCITY, VELOCITY, size=6)
        tau = rng.uniform(-1.0, 1.0, size=6) * EFFORT
        M = pin.crba(model, data, q).copy()
        if np.allclose(np.tril(M, -1), 0.0):  # some versions fill only the upper triangle
            M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(M, M.T, atol=TOL, rtol=0)
        assert np.linalg.eigvalsh(M).min() > 0.0
        # column k of M: inverse-dynamics torque for unit acceleration k at rest, minus gravity
        zero = np.zeros(6)
        g = pin.rnea(model, data, q, zero, zero).copy()
        M_rnea = np.column_stack([pin.rnea(model, data, q, zero, e) - g for e in np.eye(6)])
        np.testing.assert_allclose(M_rnea, M_rnea.T, atol=TOL, rtol=0)
        np.testing.assert_allclose(M, M_rnea, atol=TOL, rtol=0)
        ddq = pin.aba(model, data, q, v, tau).copy()
        nle = pin.nonLinearEffects(model, data, q, v).copy()
        np.testing.assert_allclose(M @ ddq + nle, tau, atol=TOL, rtol=0)
