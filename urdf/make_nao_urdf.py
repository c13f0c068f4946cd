"""Generate the project's NAO URDF (torso, head, bottom camera, left arm) and its meshes.

Run from anywhere: ``python urdf/make_nao_urdf.py``. It writes ``urdf/nao_left_arm.urdf`` and
``urdf/meshes/unit_sphere.obj`` (a unit icosphere, scaled in the URDF to make ellipsoids).

Kinematics are NAO V5's published offsets, axes and limits. The visual geometry is built from
three simple solids only, so the analytic renderer can reproduce it exactly:

- capsule: a cylinder plus a sphere of the same radius centred on each end face (the union is
  a capsule; readers recognise the pattern, see renderers/urdf_geometry.py);
- sphere;
- ellipsoid: ``meshes/unit_sphere.obj`` with ``scale`` = the three semi-axes.

Sizes were fitted to the authors' Gazebo renders of the real NAO meshes
(``experiments/fit_arm_geometry.py`` reports the silhouette IoU).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
URDF_PATH = HERE / "nao_left_arm.urdf"
SPHERE_MESH = HERE / "meshes" / "unit_sphere.obj"

ARM_COLOR = (0.16, 0.16, 0.16, 1.0)

# (name, parent, child, type, origin xyz, origin rpy, axis, limits)
JOINTS = [
    ("HeadYaw", "torso", "Neck", "revolute", (0, 0, 0.1265), (0, 0, 0), (0, 0, 1), (-2.08567, 2.08567)),
    ("HeadPitch", "Neck", "Head", "revolute", (0, 0, 0), (0, 0, 0), (0, 1, 0), (-0.671952, 0.514872)),
    ("CameraBottom_sensor_fixedjoint", "Head", "CameraBottom_frame", "fixed",
     (0.05071, 0, 0.01774), (0, 0.692896, 0), None, None),
    ("LShoulderPitch", "torso", "LShoulder", "revolute", (0, 0.098, 0.100), (0, 0, 0), (0, 1, 0),
     (-2.08567, 2.08567)),
    ("LShoulderRoll", "LShoulder", "LBicep", "revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1),
     (-0.314159, 1.32645)),
    ("LElbowYaw", "LBicep", "LElbow", "revolute", (0.105, 0.015, 0), (0, 0, 0), (1, 0, 0),
     (-2.08567, 2.08567)),
    ("LElbowRoll", "LElbow", "LForeArm", "revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1),
     (-1.54462, -0.0349066)),
    ("LWristYaw", "LForeArm", "l_wrist", "revolute", (0.05595, 0, 0), (0, 0, 0), (1, 0, 0),
     (-1.82387, 1.82387)),
    ("LHand", "l_wrist", "l_gripper", "fixed", (0.05775, 0, -0.01231), (0, 0, 0), None, None),
]

# Visual geometry per link, in the link's frame (metres). Fitted, see the module docstring.
GEOMETRY = {
    "LBicep": [
        ("capsule", (0.02, 0.0, 0.0), (0.085, 0.012, 0.0), 0.0214),
    ],
    "LElbow": [
        ("sphere", (0.0, 0.0, 0.0), 0.0277),
    ],
    "LForeArm": [
        # Reaches past the wrist joint: NAO's forearm shell covers the wrist and the hand's base.
        ("capsule", (0.0, 0.0, 0.0), (0.1072, 0.0, 0.0), 0.0213),
    ],
    "l_wrist": [
        ("ellipsoid", (0.0496, -0.0017, 0.0100), (0.0, 0.0, 0.0), (0.0395, 0.0359, 0.0223)),
        # thumb
        ("capsule", (0.030, 0.018, -0.020), (0.060, 0.028, -0.030), 0.0074),
    ],
}

JOINT_EFFORT, JOINT_VELOCITY = 10.0, 10.0


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _rpy_from_z_to(direction: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw (URDF convention R = Rz(y) Ry(p) Rx(r)) turning +z onto `direction`."""
    d = direction / np.linalg.norm(direction)
    # R = Rz(yaw) Ry(pitch): the image of z is (cos y sin p, sin y sin p, cos p).
    pitch = math.acos(max(-1.0, min(1.0, d[2])))
    yaw = math.atan2(d[1], d[0]) if abs(math.sin(pitch)) > 1e-12 else 0.0
    return 0.0, pitch, yaw


def _visual(xyz, rpy, geometry_xml: str) -> str:
    return (
        f"    <visual>\n"
        f'      <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
        f"      <geometry>{geometry_xml}</geometry>\n"
        f'      <material name="arm_grey"/>\n'
        f"    </visual>\n"
    )


def _visuals(primitives) -> str:
    out = []
    for prim in primitives:
        kind = prim[0]
        if kind == "sphere":
            _, c, r = prim
            out.append(_visual(c, (0, 0, 0), f'<sphere radius="{r:.6g}"/>'))
        elif kind == "capsule":
            _, p0, p1, r = prim
            p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
            length = float(np.linalg.norm(p1 - p0))
            rpy = _rpy_from_z_to(p1 - p0)
            out.append(_visual((p0 + p1) / 2, rpy,
                               f'<cylinder radius="{r:.6g}" length="{length:.6g}"/>'))
            for end in (p0, p1):
                out.append(_visual(end, (0, 0, 0), f'<sphere radius="{r:.6g}"/>'))
        elif kind == "ellipsoid":
            _, c, rpy, axes = prim
            mesh = f'<mesh filename="meshes/unit_sphere.obj" scale="{_fmt(axes)}"/>'
            out.append(_visual(c, rpy, mesh))
        else:
            raise ValueError(f"Expected a sphere, capsule or ellipsoid; got {kind!r}")
    return "".join(out)


def _link(name: str, primitives) -> str:
    # A tiny inertial keeps PyBullet from warning; the world is kinematic (poses are reset).
    inertial = ('    <inertial><mass value="0.1"/><origin xyz="0 0 0"/>'
                '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>\n')
    return f'  <link name="{name}">\n{inertial}{_visuals(primitives)}  </link>\n'


def _joint(name, parent, child, jtype, xyz, rpy, axis, limits) -> str:
    s = (f'  <joint name="{name}" type="{jtype}">\n'
         f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
         f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n')
    if jtype == "revolute":
        s += (f'    <axis xyz="{_fmt(axis)}"/>\n'
              f'    <limit lower="{limits[0]}" upper="{limits[1]}" effort="{JOINT_EFFORT}" '
              f'velocity="{JOINT_VELOCITY}"/>\n')
    return s + "  </joint>\n"


def urdf_text(geometry=None) -> str:
    """The URDF document for the given per-link geometry (default: the fitted GEOMETRY)."""
    geometry = GEOMETRY if geometry is None else geometry
    links = ["torso"] + [j[2] for j in JOINTS]
    body = "".join(_link(name, geometry.get(name, [])) for name in links)
    body += "".join(_joint(*j) for j in JOINTS)
    return (
        '<?xml version="1.0"?>\n'
        "<!-- Generated by urdf/make_nao_urdf.py; edit that script, not this file. -->\n"
        '<robot name="nao_left_arm">\n'
        f'  <material name="arm_grey"><color rgba="{_fmt(ARM_COLOR)}"/></material>\n'
        f"{body}</robot>\n"
    )


def write_sphere_mesh(path: Path = SPHERE_MESH, subdivisions: int = 3) -> None:
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    path.write_text(trimesh.exchange.obj.export_obj(mesh, include_normals=True))


def write_urdf(path: Path = URDF_PATH, geometry=None) -> Path:
    path.write_text(urdf_text(geometry))
    return path


if __name__ == "__main__":
    write_sphere_mesh()
    print(write_urdf())
