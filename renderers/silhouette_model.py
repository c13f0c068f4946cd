"""The analytic forward model: URDF kinematics + pinhole camera + soft silhouette shader.

    model = SilhouetteModel()               # or pixelai.load_forward_model("silhouette", **options)
    image = model(mu)                       # mu (B, 4) rad -> (B, 1, 56, 80) in [0, 1], differentiable
    model.set_sharpness(SharpnessSchedule().at(step))   # optional coarse-to-fine

The parts are passed in, pytorch3d style, and each is usable alone:
`ArmKinematics` (link poses in the camera frame), `PinholeCamera` (the observation's rays),
`SoftSilhouetteShader` (coverage and grey levels) and the `ArmGeometry` read from the URDF.
The default grey levels were measured from the world's own renders (see
renderers/soft_silhouette.py), so nothing here imports pybullet.
"""

from __future__ import annotations

import numpy as np
import torch

from pixelai.forward_model import ForwardModel

from .arm_kinematics import ArmKinematics
from .camera import CAMERA_LINK
from .pinhole import PinholeCamera
from .soft_silhouette import Capsules, Ellipsoids, SoftSilhouetteShader, _Inputs, shade_backward, shade_forward
from .urdf_geometry import ArmGeometry, read_geometry


class SilhouetteModel(ForwardModel):
    """g(mu) by forward kinematics and a differentiable soft silhouette of the URDF's solids.

    geometry: the solids (default: read from `urdf`).
    kinematics: an ArmKinematics over (at least) geometry.links with reference=its camera_link
        (default: built from `urdf`, joints JOINT_NAMES, head at HEAD_POSE).
    camera: a PinholeCamera (default: the observation grid of NAO's bottom camera).
    shader: a SoftSilhouetteShader (default: settings calibrated on the world's renders).
    urdf: path of the URDF for the defaults (default: the project's NAO, renderers.urdf_path()).

    forward(mu): mu (B, n) rad in the order of `joint_names` -> (B, 1, H, W) in [0, 1], in mu's
    dtype. The parts' kernels run in one autograd node; a kinematics or shader whose class
    overrides `forward` is called through it instead (the composed path). Buffers are float32
    (``.double()`` for float64 arithmetic, on the float32-rounded constants; ``.to(device)`` for CUDA).
    """

    def __init__(self, *, geometry: ArmGeometry | None = None, kinematics: ArmKinematics | None = None,
                 camera: PinholeCamera | None = None, shader: SoftSilhouetteShader | None = None, urdf=None):
        super().__init__()
        geometry = read_geometry(urdf) if geometry is None else geometry
        if len(geometry) == 0:
            raise ValueError("Expected geometry with at least one solid; got none")
        if kinematics is None:
            kinematics = ArmKinematics(geometry.links, urdf=urdf, reference=CAMERA_LINK)
        if kinematics.reference != kinematics.camera_link:
            raise ValueError("Expected kinematics expressed in its camera frame "
                             f"(reference={kinematics.camera_link!r}); got reference={kinematics.reference!r}")
        missing = [n for n in geometry.links if n not in kinematics.links]
        if missing:
            raise ValueError(f"Expected kinematics over every link with solids; got {missing} missing "
                             f"from {kinematics.links}")
        self.geometry = geometry
        self.kinematics = kinematics
        self.camera = camera or PinholeCamera()
        self.shader = shader or SoftSilhouetteShader()
        self.joint_names = kinematics.joint_names
        self.image_shape = self.camera.image_shape

        index = {name: i for i, name in enumerate(kinematics.links)}
        # Capsules and spheres (zero-length capsules) as homogeneous start point and axis vector.
        rows, links, radii = [], [], []
        for c in geometry.capsules:
            p0, p1 = np.array(c.p0), np.array(c.p1)
            rows.append(np.stack([np.append(p0, 1.0), np.append(p1 - p0, 0.0)], axis=1))
            links.append(index[c.link])
            radii.append(c.radius)
        for s in geometry.spheres:
            rows.append(np.stack([np.append(s.centre, 1.0), np.zeros(4)], axis=1))
            links.append(index[s.link])
            radii.append(s.radius)
        self.register_buffer("capsule_points", torch.tensor(np.array(rows).reshape(-1, 4, 2)))
        self.register_buffer("capsule_links", torch.tensor(links, dtype=torch.long))
        self.register_buffer("capsule_radius", torch.tensor(radii, dtype=torch.float64))
        # Ellipsoids: link frame -> unit-sphere space is x -> W x - W c, W = diag(1 / axes) R^T.
        to_unit, offset, axes, links = [], [], [], []
        for e in geometry.ellipsoids:
            w = np.diag(1.0 / np.array(e.semi_axes)) @ np.array(e.rotation).T
            to_unit.append(w)
            offset.append(w @ np.array(e.centre))
            axes.append(e.semi_axes)
            links.append(index[e.link])
        self.register_buffer("ellipsoid_to_unit", torch.tensor(np.array(to_unit).reshape(-1, 3, 3)))
        self.register_buffer("ellipsoid_offset", torch.tensor(np.array(offset).reshape(-1, 3)))
        self.register_buffer("ellipsoid_axes", torch.tensor(np.array(axes).reshape(-1, 3)))
        self.register_buffer("ellipsoid_links", torch.tensor(links, dtype=torch.long))
        self._anchor_solids(kinematics, to_unit, offset)
        self.float()

    def _anchor_solids(self, kinematics: ArmKinematics, to_unit: list, offset: list) -> None:
        """Buffers of the fused path (_Render), which places the solids straight from the frames
        right after each rotation: a link is (that frame) @ C, so capsule points become C P and
        an ellipsoid's W and offset W' = W C_R^T and offset + W' C_t. Solids on constant frames
        hang from an identity frame appended after the R rotations."""
        r = len(kinematics.axes)
        anchors = [kinematics.anchors[i] for i in self.capsule_links.tolist() + self.ellipsoid_links.tolist()]
        index = [r if a is None else a for a, _ in anchors]
        self._fixed_anchor = r in index
        k = len(self.capsule_links)
        points = [c @ p for (_, c), p in zip(anchors[:k], self.capsule_points.numpy())]
        w = [np.array(t) @ c[:3, :3].T for (_, c), t in zip(anchors[k:], to_unit)]
        off = [np.array(o) + wi @ c[:3, 3] for (_, c), o, wi in zip(anchors[k:], offset, w)]
        self.register_buffer("anchored_points", torch.tensor(np.array(points).reshape(-1, 4, 2)))
        self.register_buffer("anchored_to_unit", torch.tensor(np.array(w).reshape(-1, 3, 3)))
        self.register_buffer("anchored_offset", torch.tensor(np.array(off).reshape(-1, 3)))
        self.register_buffer("capsule_anchors", torch.tensor(index[:k], dtype=torch.long))
        self.register_buffer("ellipsoid_anchors", torch.tensor(index[k:], dtype=torch.long))
        # For the backward pass: the rotations' axes (homogeneous, in their own frames) and
        # which solids (capsules, then ellipsoids) each moves.
        self.register_buffer("joint_axes", torch.tensor(np.concatenate([kinematics.axes, np.zeros((r, 1))], 1)))
        self.register_buffer("_vee", torch.tensor([7, 2, 3]))  # (2,1), (0,2), (1,0) of a flat 3x3
        self.register_buffer("solid_moves", kinematics.moves[:, torch.cat([self.capsule_links, self.ellipsoid_links])])

    def set_sharpness(self, sharpness: float) -> None:
        """Change the shader's sharpness (coarse to fine: see SharpnessSchedule)."""
        self.shader.set_sharpness(sharpness)

    def primitives(self, links: torch.Tensor) -> tuple[Capsules, Ellipsoids]:
        """The solids in the camera frame, from link poses (B, L, 4, 4) in the camera frame."""
        return self._solids(*_PlaceSolids.apply(links, self), links.dtype)

    def _solids(self, start, axis, to_unit, eye, dtype) -> tuple[Capsules, Ellipsoids]:
        return (Capsules(start, axis, self.capsule_radius.to(dtype)),
                Ellipsoids(to_unit, eye, self.ellipsoid_axes.to(dtype)))

    def _render(self, mu: torch.Tensor, *, coverage: bool) -> torch.Tensor:
        if type(self.kinematics).forward is ArmKinematics.forward and \
                type(self.shader).forward is SoftSilhouetteShader.forward:
            image = _Render.apply(mu, self, coverage)  # the three parts' kernels in one autograd node
        else:
            capsules, ellipsoids = self.primitives(self.kinematics(mu).links)
            shade = self.shader.coverage if coverage else self.shader
            image = shade(capsules, ellipsoids, self.camera.rays, pixel_angle=self.camera.pixel_angle,
                          near=self.camera.near)
        return image.view(mu.shape[0], 1, *self.image_shape)

    def _shader_inputs(self, solids, coverage: bool):
        s = self.shader.settings
        grey = (0.0, 1.0) if coverage else (s.background, s.arm)
        return self.shader.prepare(*solids, self.camera.rays, self.camera.pixel_angle, self.camera.near, *grey)

    def predict(self, mu: torch.Tensor) -> torch.Tensor:
        """mu (B, n) rad -> the grey image (B, 1, 56, 80) in [0, 1], in mu's dtype."""
        return self._render(mu, coverage=False)

    def coverage(self, mu: torch.Tensor) -> torch.Tensor:
        """The arm's soft coverage (B, 1, H, W) in [0, 1] (threshold 0.5 for a silhouette)."""
        return self._render(self.check_mu(mu), coverage=True)


def _place(links: torch.Tensor, model: SilhouetteModel):
    """Capsules (start, axis) and ellipsoids (to_unit, eye) in the camera frame from the link
    poses (B, L, 4, 4), and what _place_backward needs."""
    dtype = links.dtype
    top = links[:, :, :3]  # (B, L, 3, 4)
    points = model.capsule_points.to(dtype)
    pts = top.index_select(1, model.capsule_links) @ points  # (B, K, 3, 2)
    pose = top.index_select(1, model.ellipsoid_links)  # (B, E, 3, 4)
    w = model.ellipsoid_to_unit.to(dtype)
    to_unit = w @ pose[..., :3].transpose(-1, -2)
    origin = pose[..., 3:]
    eye = -(to_unit @ origin)[..., 0] - model.ellipsoid_offset.to(dtype)
    return (pts[..., 0], pts[..., 1], to_unit, eye), (points, w, to_unit, origin)


def _place_anchored(joints: torch.Tensor, model: SilhouetteModel):
    """Capsules (start, axis) and ellipsoids (to_unit, eye) in the camera frame straight from the
    frames right after each rotation (B, R, 4, 4) (SilhouetteModel._anchor_solids)."""
    dtype = joints.dtype
    if model._fixed_anchor:
        joints = torch.cat([joints, torch.eye(4, dtype=dtype, device=joints.device).expand(joints.shape[0], 1, 4, 4)], 1)
    top = joints[:, :, :3]
    pts = top.index_select(1, model.capsule_anchors) @ model.anchored_points.to(dtype)  # (B, K, 3, 2)
    pose = top.index_select(1, model.ellipsoid_anchors)  # (B, E, 3, 4)
    to_unit = model.anchored_to_unit.to(dtype) @ pose[..., :3].transpose(-1, -2)
    eye = (to_unit @ pose[..., 3:])[..., 0].neg_().sub_(model.anchored_offset.to(dtype))
    return pts[..., 0], pts[..., 1], to_unit, eye


def _place_backward(grads, saved, model: SilhouetteModel, shape) -> torch.Tensor:
    """d loss / d links (B, L, 4, 4) from the gradients of (start, axis, to_unit, eye)."""
    g_start, g_axis, g_to_unit, g_eye = grads
    points, w, to_unit, origin = saved
    grad = g_start.new_zeros(shape)
    top = grad[:, :, :3]
    top.index_add_(1, model.capsule_links, torch.stack([g_start, g_axis], dim=-1) @ points.transpose(-1, -2))
    # eye = -to_unit o - offset, to_unit = W R^T.
    g_m = g_to_unit - g_eye[..., None] @ origin.transpose(-1, -2)
    g_o = -(to_unit.transpose(-1, -2) @ g_eye[..., None])
    top.index_add_(1, model.ellipsoid_links, torch.cat([g_m.transpose(-1, -2) @ w, g_o], dim=-1))
    return grad


class _PlaceSolids(torch.autograd.Function):
    """The solids in the camera frame from the link poses, with the backward pass written out
    (a few small products)."""

    @staticmethod
    def forward(ctx, links, model: SilhouetteModel):
        solids, saved = _place(links, model)
        ctx.save_for_backward(*saved)
        ctx.model, ctx.shape = model, links.shape
        return solids

    @staticmethod
    def backward(ctx, *grads):
        return _place_backward(grads, ctx.saved_tensors, ctx.model, ctx.shape), None


def _joint_gradient(model: SilhouetteModel, joints: torch.Tensor, x: _Inputs, grads) -> torch.Tensor:
    """d loss / d mu (B, n) from the gradients (p0, u, to_unit, eye) of the solids in the camera
    frame, given the frames right after each rotation (B, R, 4, 4).

    Rotation r turning at unit rate about the axis w through o moves a point p by w x (p - o), a
    vector v by w x v, and an ellipsoid's to_unit m = W R^T by -m [w]x and its eye by m (w x o).
    By the triple product, g . (w x v) = w . (v x g), every moved solid adds w . (S - o x F) to
    d loss / d q_r, with S = p0 x g_p0 + u x g_u, F = g_p0 for a capsule and S = -vee(N - N^T)
    (N = m^T g_m), F = -m^T g_eye for an ellipsoid.
    """
    g_p0, g_u, g_m, g_eye = grads
    m_t = x.m.transpose(-1, -2)
    asym = m_t @ g_m
    asym = asym - asym.transpose(-1, -2)
    torque = torch.cat([torch.linalg.cross(x.p0, g_p0) + torch.linalg.cross(x.u, g_u),
                        asym.flatten(-2).index_select(-1, model._vee).neg_()], dim=1)  # S, (B, K + E, 3)
    force = torch.cat([g_p0, (m_t @ g_eye[..., None])[..., 0].neg_()], dim=1)  # F
    per_joint = model.solid_moves.to(g_p0.dtype) @ torch.cat([torque, force], dim=-1)  # (B, R, 6)
    axis = (joints * model.joint_axes.to(g_p0.dtype)[:, None]).sum(-1)[..., :3]  # in the camera frame
    grad_r = (axis * (per_joint[..., :3] - torch.linalg.cross(joints[..., :3, 3], per_joint[..., 3:]))).sum(-1)
    kinematics = model.kinematics
    if kinematics._in_order:
        return grad_r
    grad_mu = grad_r.new_zeros(grad_r.shape[0], len(kinematics.joint_names))
    grad_mu[:, kinematics.columns] = grad_r
    return grad_mu


class _Render(torch.autograd.Function):
    """mu (B, n) -> image (B, P): the rotations' frames of ArmKinematics, the solids placed
    straight from them and the shader's kernel in one node; backward: the shader's, then the
    joints' rigid-motion derivatives (_joint_gradient). At batch 1 the cost is mostly the number
    of small tensor operations, which this path keeps low (one node, no link frames, no 4x4
    gradients)."""

    @staticmethod
    def forward(ctx, mu, model: SilhouetteModel, coverage: bool):
        _, joints = model.kinematics._evaluate(mu, outputs=False)
        solids = _place_anchored(joints, model)
        x, layouts, k = model._shader_inputs(model._solids(*solids, mu.dtype), coverage)
        image, planes = shade_forward(x, layouts, k, keep=ctx.needs_input_grad[0])
        ctx.save_for_backward(joints, *x)
        ctx.model, ctx.layouts, ctx.constants, ctx.planes = model, layouts, k, planes
        return image

    @staticmethod
    def backward(ctx, grad_image):
        joints, *rest = ctx.saved_tensors
        x = _Inputs(*rest)
        grads = shade_backward(grad_image, x, ctx.layouts, ctx.constants, ctx.planes)
        ctx.planes = None
        return _joint_gradient(ctx.model, joints, x, grads), None, None
