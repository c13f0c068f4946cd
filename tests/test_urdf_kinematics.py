"""The URDF carries NAO's published kinematics; pytorch-kinematics and PyBullet agree with it."""

import numpy as np
import pytest
import torch

from pixelai.constants import HEAD_POSE, JOINT_LIMITS

ARM = ("LShoulderPitch", "LShoulderRoll", "LElbowYaw", "LElbowRoll", "LWristYaw")


def _rot(axis, q):
    c, s = np.cos(q), np.sin(q)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _tf(xyz, rot=np.eye(3)):
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, xyz
    return t


def expected_hand(q):
    """Hand (l_gripper) frame in the torso frame from facts.md's offsets, computed by hand."""
    sp, sr, ey, er, wy = q
    t = _tf((0, 0.098, 0.100), _rot("y", sp)) @ _tf((0, 0, 0), _rot("z", sr))
    t = t @ _tf((0.105, 0.015, 0), _rot("x", ey)) @ _tf((0, 0, 0), _rot("z", er))
    t = t @ _tf((0.05595, 0, 0), _rot("x", wy)) @ _tf((0.05775, 0, -0.01231))
    return t


def expected_camera(yaw, pitch):
    t = _tf((0, 0, 0.1265), _rot("z", yaw)) @ _tf((0, 0, 0), _rot("y", pitch))
    return t @ _tf((0.05071, 0, 0.01774), _rot("y", 0.692896))


POSES = [np.zeros(5), np.array([0.5, 0.2, -0.7, -0.9, 0.3]), np.array([-1.0, 1.2, 1.5, -0.1, -1.0]),
         np.array([1.9, -0.3, 0.2, -1.5, 0.0])]


@pytest.fixture(scope="module")
def chain():
    pk = pytest.importorskip("pytorch_kinematics")
    from renderers.assets import urdf_path

    return pk.build_chain_from_urdf(urdf_path().read_bytes()).to(dtype=torch.float64)


def test_zero_pose_is_the_sum_of_offsets():
    hand = expected_hand(np.zeros(5))[:3, 3]
    assert np.allclose(hand, (0.105 + 0.05595 + 0.05775, 0.098 + 0.015, 0.100 - 0.01231))


@pytest.mark.parametrize("q", POSES)
def test_pytorch_kinematics_matches_offsets(chain, q):
    names = chain.get_joint_parameter_names()
    values = dict(zip(ARM, q), **HEAD_POSE)
    th = torch.tensor([[values.get(n, 0.0) for n in names]], dtype=torch.float64)
    fk = chain.forward_kinematics(th)
    hand = fk["l_gripper"].get_matrix()[0].numpy()
    assert np.abs(hand - expected_hand(q)).max() < 1e-6
    cam = fk["CameraBottom_frame"].get_matrix()[0].numpy()
    assert np.abs(cam - expected_camera(HEAD_POSE["HeadYaw"], HEAD_POSE["HeadPitch"])).max() < 1e-6


@pytest.mark.parametrize("q", POSES)
def test_pybullet_matches_offsets(q):
    p = pytest.importorskip("pybullet")
    from renderers.assets import urdf_path

    client = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(urdf_path()), useFixedBase=True, physicsClientId=client)
        index = {p.getJointInfo(robot, i, physicsClientId=client)[1].decode(): i
                 for i in range(p.getNumJoints(robot, physicsClientId=client))}
        for name, value in zip(ARM, q):
            p.resetJointState(robot, index[name], float(value), physicsClientId=client)
        pos, orn = p.getLinkState(robot, index["LHand"], computeForwardKinematics=True, physicsClientId=client)[4:6]
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        t = expected_hand(q)
        assert np.abs(np.array(pos) - t[:3, 3]).max() < 1e-6
        assert np.abs(rot - t[:3, :3]).max() < 1e-6
    finally:
        p.disconnect(client)


def test_limits_in_urdf_match_constants():
    yourdfpy = pytest.importorskip("yourdfpy")
    from renderers.assets import urdf_path

    robot = yourdfpy.URDF.load(str(urdf_path()), load_meshes=False)
    for name, (lo, hi) in JOINT_LIMITS.items():
        joint = robot.joint_map[name]
        assert joint.limit.lower == pytest.approx(lo) and joint.limit.upper == pytest.approx(hi)


def test_generated_urdf_is_up_to_date():
    import importlib.util

    from tests.conftest import ROOT

    spec = importlib.util.spec_from_file_location("make_nao_urdf", ROOT / "urdf" / "make_nao_urdf.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert (ROOT / "urdf" / "nao_left_arm.urdf").read_text() == module.urdf_text(), \
        "urdf/nao_left_arm.urdf is stale: run python urdf/make_nao_urdf.py"
