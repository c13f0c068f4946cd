"""The arm's visual geometry, read from the URDF as simple solids for the analytic renderer.

Every visual element of the URDF becomes one of three solids, in its link's frame (metres):

- a cylinder with a sphere of the same radius centred on each end face -> one `Capsule`;
- any other sphere -> `Sphere`;
- a mesh whose vertices lie on a sphere about its origin (``meshes/unit_sphere.obj``), scaled
  by the URDF's ``scale`` -> `Ellipsoid` with semi-axes radius * scale;
- any other mesh, box or lone cylinder -> the `Ellipsoid` with the same volume, centre and
  second moments (trimesh's mass properties), an approximation reported by `fitted`.

Nothing is copied by hand: changing the URDF changes both the PyBullet world and this model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

SPHERE_MESH_TOLERANCE = 1e-3
"""Relative spread of vertex radii below which a mesh counts as a (scaled) sphere."""


@dataclass(frozen=True)
class Capsule:
    """The set of points within `radius` of the segment p0-p1 (link frame, metres)."""

    link: str
    p0: Vec3
    p1: Vec3
    radius: float


@dataclass(frozen=True)
class Sphere:
    """A ball of `radius` about `centre` (link frame, metres)."""

    link: str
    centre: Vec3
    radius: float


@dataclass(frozen=True)
class Ellipsoid:
    """{centre + rotation @ (semi_axes * v) : |v| <= 1} in the link frame (metres).

    rotation: 3x3 rotation matrix (rows), its columns the directions of the semi-axes.
    fitted: True when the solid approximates a mesh of another shape (moment-matched).
    """

    link: str
    centre: Vec3
    rotation: Mat3
    semi_axes: Vec3
    fitted: bool = False


@dataclass(frozen=True)
class ArmGeometry:
    """All solids of the robot's visuals, grouped by kind."""

    capsules: tuple[Capsule, ...] = ()
    spheres: tuple[Sphere, ...] = ()
    ellipsoids: tuple[Ellipsoid, ...] = ()

    @property
    def links(self) -> tuple[str, ...]:
        """Names of the links that carry at least one solid, in order of first appearance."""
        names = [s.link for group in (self.capsules, self.spheres, self.ellipsoids) for s in group]
        return tuple(dict.fromkeys(names))

    def __len__(self) -> int:
        return len(self.capsules) + len(self.spheres) + len(self.ellipsoids)


def _vec(x) -> Vec3:
    return tuple(float(v) for v in np.asarray(x, dtype=np.float64).reshape(3))


def _mat(m) -> Mat3:
    return tuple(_vec(row) for row in np.asarray(m, dtype=np.float64).reshape(3, 3))


def _moment_ellipsoid(mesh, link: str, transform: np.ndarray) -> Ellipsoid:
    """The solid ellipsoid with the mesh's volume-weighted centre and second moments."""
    if not mesh.is_volume:
        raise ValueError(f"Expected a closed mesh (a volume) on link {link!r}; got an open or inconsistent mesh")
    mass = mesh.mass_properties
    volume = float(mass["volume"])
    # Inertia of a solid ellipsoid (density 1): I_x = V (b^2 + c^2) / 5, and so on.
    inertia, axes = np.linalg.eigh(np.asarray(mass["inertia"], dtype=np.float64))
    squares = 5.0 / (2.0 * volume) * (inertia.sum() - 2.0 * inertia)
    if not np.all(squares > 0):
        raise ValueError(f"Expected a mesh with a positive extent on every axis on link {link!r}; got {squares}")
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    rotation = transform[:3, :3] @ axes
    centre = transform[:3, :3] @ np.asarray(mass["center_mass"]) + transform[:3, 3]
    return Ellipsoid(link, _vec(centre), _mat(rotation), _vec(np.sqrt(squares)), fitted=True)


def _mesh_solid(mesh, scale, link: str, transform: np.ndarray) -> Ellipsoid:
    """An ellipsoid for a mesh visual: exact for a scaled sphere, moment-matched otherwise."""
    scale = np.broadcast_to(np.asarray(1.0 if scale is None else scale, dtype=np.float64), (3,))
    radii = np.linalg.norm(mesh.vertices, axis=1)
    radius = float(radii.mean())
    if radius > 0 and float(np.ptp(radii)) <= SPHERE_MESH_TOLERANCE * radius:
        return Ellipsoid(link, _vec(transform[:3, 3]), _mat(transform[:3, :3]), _vec(radius * scale))
    scaled = mesh.copy()
    scaled.apply_scale(scale)
    return _moment_ellipsoid(scaled, link, transform)


def _capsules_from_cylinders(link: str, cylinders, spheres, tolerance: float):
    """Pair each cylinder with the two spheres on its end faces; return capsules and leftovers."""
    capsules, lone_cylinders, used = [], [], set()
    for transform, radius, length in cylinders:
        ends = [transform[:3, :3] @ np.array([0.0, 0.0, h]) + transform[:3, 3] for h in (-length / 2, length / 2)]
        match = []
        for end in ends:
            for i, (centre, r) in enumerate(spheres):
                if i not in used and i not in match and abs(r - radius) <= tolerance * radius \
                        and np.linalg.norm(centre - end) <= tolerance * radius:
                    match.append(i)
                    break
        if len(match) == 2:
            used.update(match)
            p0, p1 = (spheres[i][0] for i in match)
            capsules.append(Capsule(link, _vec(p0), _vec(p1), float(radius)))
        else:
            lone_cylinders.append((transform, radius, length))
    rest = [s for i, s in enumerate(spheres) if i not in used]
    return capsules, lone_cylinders, rest


def read_geometry(urdf=None, *, links=None, tolerance: float = 1e-3) -> ArmGeometry:
    """Read the visual solids of the URDF (default: the project's NAO, `renderers.assets.urdf_path`).

    urdf: path of the URDF file.
    links: names of the links to read (None: every link with visuals).
    tolerance: relative tolerance (of the radius) for matching a cylinder's end spheres.
    """
    import trimesh
    import yourdfpy

    from .assets import urdf_path

    path = Path(urdf) if urdf is not None else urdf_path()
    if not path.is_file():
        raise FileNotFoundError(f"Expected a URDF file; got {path}")
    robot = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    names = [link.name for link in robot.robot.links]
    if links is not None:
        unknown = sorted(set(links) - set(names))
        if unknown:
            raise ValueError(f"Expected link names of {path.name} ({names}); got unknown {unknown}")
    capsules, spheres, ellipsoids = [], [], []
    for link in robot.robot.links:
        if links is not None and link.name not in links:
            continue
        cylinders, balls = [], []
        for visual in link.visuals:
            transform = np.eye(4) if visual.origin is None else np.asarray(visual.origin, dtype=np.float64)
            g = visual.geometry
            if g.sphere is not None:
                balls.append((transform[:3, 3].copy(), float(g.sphere.radius)))
            elif g.cylinder is not None:
                cylinders.append((transform, float(g.cylinder.radius), float(g.cylinder.length)))
            elif g.box is not None:
                box = trimesh.creation.box(extents=np.asarray(g.box.size, dtype=np.float64))
                ellipsoids.append(_moment_ellipsoid(box, link.name, transform))
            elif g.mesh is not None:
                mesh = trimesh.load(yourdfpy.filename_handler_magic(g.mesh.filename, dir=str(path.parent)),
                                    force="mesh")
                ellipsoids.append(_mesh_solid(mesh, g.mesh.scale, link.name, transform))
            else:
                raise ValueError(f"Expected a sphere, cylinder, box or mesh visual on link {link.name!r}; got {g}")
        caps, lone, rest = _capsules_from_cylinders(link.name, cylinders, balls, tolerance)
        capsules += caps
        spheres += [Sphere(link.name, _vec(c), r) for c, r in rest]
        for transform, radius, length in lone:
            cylinder = trimesh.creation.cylinder(radius=radius, height=length, sections=64)
            ellipsoids.append(_moment_ellipsoid(cylinder, link.name, transform))
    return ArmGeometry(tuple(capsules), tuple(spheres), tuple(ellipsoids))
