"""The analytic silhouette model: geometry, kinematics, camera, shader and the composed model."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pixelai.constants import HEAD_POSE, JOINT_NAMES, NAO_GAUSSIAN_COV, NAO_GAUSSIAN_MEAN
from renderers.arm_kinematics import ArmKinematics, build_chain
from renderers.camera import CAMERA_LINK, CameraSpec
from renderers.pinhole import PinholeCamera, PixelGrid
from renderers.silhouette_model import SilhouetteModel
from renderers.soft_silhouette import (Capsules, Ellipsoids, ShaderSettings, SharpnessSchedule,
                                       SoftSilhouetteShader)
from renderers.urdf_geometry import read_geometry

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "urdf"))
import make_nao_urdf  # noqa: E402

# Poses within the joint limits that put solids behind the camera (asserted below).
STRADDLING_POSE = (-1.390447, 0.506145, 2.08567, -1.54462)  # a capsule crosses the camera plane
BEHIND_POSE = (-2.08567, -0.314159, -2.08567, -1.54462)  # every capsule behind the camera


def small_model(**settings):
    """A float64 model on a 16x12 grid (for gradcheck)."""
    grid = PixelGrid(16, 12, 0, 12, frame=(16, 12))
    shader = SoftSilhouetteShader(ShaderSettings(**settings))
    return SilhouetteModel(camera=PinholeCamera(grid=grid), shader=shader).double()


@pytest.fixture(scope="module")
def model():
    return SilhouetteModel()


@pytest.fixture(autouse=True)
def one_thread():
    """These tiny problems gain nothing from threads, and lose much on a busy 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def gaussian_poses(n, seed):
    rng = np.random.default_rng(seed)
    return np.clip(rng.multivariate_normal(NAO_GAUSSIAN_MEAN, NAO_GAUSSIAN_COV, size=n),
                   [-2.08567, -0.314159, -2.08567, -1.54462], [2.08567, 1.32645, 2.08567, -0.0349066])


def camera_frame_capsule(p0, p1, r, dtype=torch.float64):
    p0, p1 = torch.tensor([p0], dtype=dtype), torch.tensor([p1], dtype=dtype)
    return Capsules(p0[None], (p1 - p0)[None], torch.tensor([r], dtype=dtype))


def no_ellipsoids(b=1, dtype=torch.float64):
    return Ellipsoids(torch.zeros(b, 0, 3, 3, dtype=dtype), torch.zeros(b, 0, 3, dtype=dtype),
                      torch.zeros(0, 3, dtype=dtype))


def sphere_ellipsoid(centre, r, dtype=torch.float64):
    """A sphere of radius r at `centre` (camera frame) as an ellipsoid."""
    c = torch.tensor(centre, dtype=dtype)
    m = torch.eye(3, dtype=dtype) / r
    return Ellipsoids(m[None, None], (-(m @ c))[None, None], torch.full((1, 3), r, dtype=dtype))


# -- geometry -------------------------------------------------------------------------------------

def test_geometry_read_from_urdf():
    g = read_geometry()
    spec = make_nao_urdf.GEOMETRY
    capsules = [(link, p) for link, prims in spec.items() for p in prims if p[0] == "capsule"]
    assert len(g.capsules) == len(capsules) and len(g.spheres) == 1 and len(g.ellipsoids) == 1
    for c, (link, (_, p0, p1, r)) in zip(g.capsules, capsules):
        assert c.link == link and c.radius == pytest.approx(r)
        assert np.allclose(c.p0, p0, atol=1e-6) and np.allclose(c.p1, p1, atol=1e-6)
    (_, centre, _, axes), = [p for p in spec["l_wrist"] if p[0] == "ellipsoid"]
    e = g.ellipsoids[0]
    assert e.link == "l_wrist" and not e.fitted
    assert np.allclose(e.centre, centre) and np.allclose(e.semi_axes, axes, rtol=1e-6)
    assert set(g.links) == {"LBicep", "LElbow", "LForeArm", "l_wrist"}


def test_geometry_fits_other_solids(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "unit_sphere.obj").write_text((ROOT / "urdf/meshes/unit_sphere.obj").read_text())
    text = make_nao_urdf.urdf_text({"LForeArm": [("sphere", (0.1, 0.0, 0.0), 0.02)]})
    # A lone cylinder (no end spheres) and a box become moment-matched ellipsoids.
    extra = ('<visual><origin xyz="0.01 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.02" length="0.1"/>'
             '</geometry></visual><visual><origin xyz="0 0.05 0" rpy="0 0 0"/><geometry>'
             '<box size="0.02 0.04 0.06"/></geometry></visual>')
    text = text.replace('<link name="LForeArm">', '<link name="LForeArm">' + extra)
    path = tmp_path / "robot.urdf"
    path.write_text(text)
    g = read_geometry(path)
    assert len(g.spheres) == 1 and not g.capsules and len(g.ellipsoids) == 2
    box, cyl = sorted(g.ellipsoids, key=lambda e: e.centre[0])  # the box is at x = 0, the cylinder at 0.01
    assert cyl.fitted and box.fitted
    # Solid cylinder: second moment along the axis L^2 / 12 = a^2 / 5; across r^2 / 4 = b^2 / 5.
    assert sorted(cyl.semi_axes) == pytest.approx(sorted([0.1 * math.sqrt(5 / 12), *[0.02 * math.sqrt(5 / 4)] * 2]),
                                                  rel=2e-3)
    assert sorted(box.semi_axes) == pytest.approx([s * math.sqrt(5 / 12) for s in (0.02, 0.04, 0.06)], rel=1e-6)
    assert np.allclose(box.centre, (0, 0.05, 0), atol=1e-9)
    with pytest.raises(ValueError, match="Expected link names"):
        read_geometry(path, links=["NoSuchLink"])


# -- kinematics -----------------------------------------------------------------------------------

def _chain_input(chain, mu):
    names = chain.get_joint_parameter_names()
    full = torch.zeros(mu.shape[0], len(names), dtype=mu.dtype)
    for i, n in enumerate(JOINT_NAMES):
        full[:, names.index(n)] = mu[:, i]
    for n, v in HEAD_POSE.items():
        full[:, names.index(n)] = v
    return full


def test_kinematics_matches_pytorch_kinematics():
    links = read_geometry().links
    kin = ArmKinematics(links).double()
    chain = build_chain()
    mu = torch.tensor(gaussian_poses(6, 0))
    pose = kin(mu)
    ref = chain.forward_kinematics(_chain_input(chain, mu))
    for i, name in enumerate(links):
        assert torch.allclose(pose.links[:, i], ref[name].get_matrix(), atol=1e-12)
    # pytorch-kinematics parses the URDF's rpy in float32, so its float64 head pose differs by ~3e-8.
    assert torch.allclose(pose.camera, ref[CAMERA_LINK].get_matrix(), atol=1e-7)
    in_camera = ArmKinematics(links, reference=CAMERA_LINK).double()(mu)
    assert torch.allclose(in_camera.camera, torch.eye(4, dtype=torch.float64).expand(6, 4, 4), atol=1e-12)
    # The folded constants are float32 buffers (like any module's until .double()).
    assert torch.allclose(in_camera.links, torch.linalg.inv(pose.camera)[:, None] @ pose.links, atol=1e-6)


def test_kinematics_matches_pybullet():
    p = pytest.importorskip("pybullet")
    from renderers.assets import urdf_path

    links = read_geometry().links
    kin = ArmKinematics(links).double()
    client = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(urdf_path()), useFixedBase=True, physicsClientId=client)
        joint, link = {}, {}
        for i in range(p.getNumJoints(robot, physicsClientId=client)):
            info = p.getJointInfo(robot, i, physicsClientId=client)
            joint[info[1].decode()], link[info[12].decode()] = i, i
        for q in gaussian_poses(3, 1):
            for name, angle in list(HEAD_POSE.items()) + list(zip(JOINT_NAMES, q)):
                p.resetJointState(robot, joint[name], float(angle), physicsClientId=client)
            pose = kin(torch.tensor(q[None]))
            for frame, name in [(pose.camera[0], CAMERA_LINK)] + [(pose.links[0, i], n) for i, n in enumerate(links)]:
                pos, orn = p.getLinkState(robot, link[name], computeForwardKinematics=True,
                                          physicsClientId=client)[4:6]
                assert np.allclose(frame[:3, 3].numpy(), pos, atol=1e-6)
                assert np.allclose(frame[:3, :3].numpy(), np.reshape(p.getMatrixFromQuaternion(orn), (3, 3)),
                                   atol=1e-6)
    finally:
        p.disconnect(physicsClientId=client)


def test_camera_pose_matches_world(world):
    pose = ArmKinematics(read_geometry().links).double()(torch.zeros(1, 4, dtype=torch.float64))
    eye, rot = world.camera_pose()
    assert np.allclose(pose.camera[0, :3, 3].numpy(), eye, atol=1e-6)
    assert np.allclose(pose.camera[0, :3, :3].numpy(), rot, atol=1e-6)


def test_kinematics_gradcheck_and_dtypes():
    kin = ArmKinematics(read_geometry().links, reference=CAMERA_LINK).double()
    mu = torch.tensor(gaussian_poses(3, 2), requires_grad=True)
    assert torch.autograd.gradcheck(lambda m: kin(m).links, (mu,))
    k32 = ArmKinematics(read_geometry().links)
    assert k32(mu.detach().float()).links.dtype == torch.float32
    assert k32(mu.detach()).links.dtype == torch.float64  # computed in mu's dtype
    with pytest.raises(ValueError, match="Expected mu of shape"):
        k32(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="Expected frame names"):
        ArmKinematics(["NoSuchLink"])
    with pytest.raises(ValueError, match="independent of"):
        ArmKinematics(["LForeArm"], reference="LBicep")


# -- camera ---------------------------------------------------------------------------------------

def test_rays_cover_the_field_of_view():
    spec = CameraSpec()
    cam = PinholeCamera(spec, grid=PixelGrid(4, 3, 0, 3, frame=(4, 3), sample_shift=(0.0, 0.0)))
    d = cam.rays.double()
    assert torch.allclose(d.norm(dim=-1), torch.ones(3, 4, dtype=torch.float64), atol=1e-6)
    # Horizontal: the world's projection uses the vertical fov and the 4:3 aspect, i.e. 60.9 deg.
    tan_h = spec.tan_half_v * 4 / 3
    assert 2 * math.degrees(math.atan(tan_h)) == pytest.approx(spec.fov_h_deg, abs=0.02)
    # Pixel centres at (j + 0.5) / 4 and (i + 0.5) / 3: the right column at 0.75 tan_h to the
    # right (-y), the top row at 2/3 tan_v up (+z).
    assert -d[0, 3, 1] / d[0, 3, 0] == pytest.approx(0.75 * tan_h, rel=1e-5)
    assert d[0, 0, 2] / d[0, 0, 0] == pytest.approx(2 / 3 * spec.tan_half_v, rel=1e-5)
    assert PinholeCamera().image_shape == (56, 80)
    with pytest.raises(ValueError, match="Expected"):
        PixelGrid(80, 60, 40, 20)


def test_rays_match_the_world_rasteriser(monkeypatch, tmp_path):
    """The hand ellipsoid is an exact mesh in PyBullet: its silhouette fixes the pixel convention."""
    pytest.importorskip("pybullet")
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "unit_sphere.obj").write_text((ROOT / "urdf/meshes/unit_sphere.obj").read_text())
    hand = {"l_wrist": [p for p in make_nao_urdf.GEOMETRY["l_wrist"] if p[0] == "ellipsoid"]}
    (tmp_path / "hand.urdf").write_text(make_nao_urdf.urdf_text(hand))
    monkeypatch.setenv("PIXELAI_URDF", str(tmp_path / "hand.urdf"))
    from renderers.nao_world import NaoWorld

    w, h = 160, 120
    model = SilhouetteModel(camera=PinholeCamera(grid=PixelGrid(w, h, 0, h, frame=(w, h))))
    shifts, ious = [], []
    with NaoWorld(resolution=(w, h)) as hand_world:
        for q in gaussian_poses(12, 3):
            hand_world.reset(q)
            seg = hand_world.segmentation()
            ys, xs = np.nonzero(seg)
            if seg.sum() < 100 or xs.min() == 0 or ys.min() == 0 or xs.max() == w - 1 or ys.max() == h - 1:
                continue
            mine = model.coverage(torch.tensor(q[None], dtype=torch.float32))[0, 0].numpy() >= 0.5
            ym, xm = np.nonzero(mine)
            shifts.append((xm.mean() - xs.mean(), ym.mean() - ys.mean()))
            ious.append((mine & seg).sum() / (mine | seg).sum())
    assert len(shifts) >= 3
    assert np.abs(np.mean(shifts, axis=0)).max() < 0.15  # frame pixels
    assert np.mean(ious) > 0.98


# -- shader ---------------------------------------------------------------------------------------

def test_sphere_silhouette_is_the_tangent_cone():
    cam = PinholeCamera(grid=PixelGrid(160, 120, 0, 120, frame=(160, 120), sample_shift=(0.0, 0.0))).double()
    shader = SoftSilhouetteShader()
    r, dist = 0.03, 0.25
    caps = camera_frame_capsule((dist, 0.0, 0.0), (dist, 0.0, 0.0), r)
    cov = shader.coverage(caps, no_ellipsoids(), cam.rays, pixel_angle=cam.pixel_angle, near=cam.near)[0]
    angle = torch.acos(cam.rays[..., 0])  # angle of each ray from the optical axis
    inside = angle < math.asin(r / dist)
    assert ((cov >= 0.5) == inside).double().mean() > 0.999
    # The same sphere as an ellipsoid gives the same coverage.
    ell = shader.coverage(Capsules(caps.start[:, :0], caps.axis[:, :0], caps.radius[:0]),
                          sphere_ellipsoid((dist, 0.0, 0.0), r), cam.rays, pixel_angle=cam.pixel_angle,
                          near=cam.near)[0]
    assert torch.allclose(ell, cov, atol=1e-9)


def test_capsule_silhouette_and_coverage_union():
    cam = PinholeCamera(grid=PixelGrid(80, 60, 0, 60, frame=(80, 60), sample_shift=(0.0, 0.0))).double()
    shader = SoftSilhouetteShader()
    kw = dict(pixel_angle=cam.pixel_angle, near=cam.near)
    caps = camera_frame_capsule((0.3, 0.05, 0.0), (0.3, -0.05, 0.0), 0.01)
    cov = shader.coverage(caps, no_ellipsoids(), cam.rays, **kw)[0]
    # Exact distance from each ray to the segment, by brute force along the segment.
    s = torch.linspace(0, 1, 2001, dtype=torch.float64)
    pts = torch.stack([torch.full_like(s, 0.3), 0.05 - 0.1 * s, torch.zeros_like(s)], -1)  # (S, 3)
    d = cam.rays.reshape(-1, 3)
    along = d @ pts.T
    dist2 = (pts * pts).sum(-1) - along ** 2
    inside = (dist2.min(1).values < 0.01 ** 2).reshape(cov.shape)
    assert ((cov >= 0.5) != inside).sum() <= 2  # pixels right on the edge may go either way
    # Two copies of the capsule: 1 - (1 - c)^2.
    two = Capsules(caps.start.repeat(1, 2, 1), caps.axis.repeat(1, 2, 1), caps.radius.repeat(2))
    assert torch.allclose(shader.coverage(two, no_ellipsoids(), cam.rays, **kw)[0], 1 - (1 - cov) ** 2, atol=1e-12)


def test_shader_gradcheck_with_all_primitive_kinds():
    cam = PinholeCamera(grid=PixelGrid(12, 9, 0, 9, frame=(12, 9))).double()
    for recompute, chunk in ((False, 8), (True, 1)):
        shader = SoftSilhouetteShader(ShaderSettings(sharpness=1.5, recompute=recompute, batch_chunk=chunk))
        g = torch.Generator().manual_seed(0)
        p0 = (torch.tensor([[[0.25, 0.05, 0.02], [0.3, -0.04, -0.03]]], dtype=torch.float64)
              + 0.01 * torch.randn(2, 2, 3, generator=g, dtype=torch.float64)).requires_grad_(True)
        u = torch.tensor([[[0.0, -0.1, 0.0], [0.02, 0.05, 0.06]]], dtype=torch.float64).repeat(2, 1, 1)
        u = (u + 0.01 * torch.randn(2, 2, 3, generator=g, dtype=torch.float64)).requires_grad_(True)
        m = (torch.diag(torch.tensor([1 / 0.04, 1 / 0.03, 1 / 0.02], dtype=torch.float64))
             + torch.randn(3, 3, generator=g, dtype=torch.float64)).expand(2, 1, 3, 3).clone().requires_grad_(True)
        eye = (-(m.detach() @ torch.tensor([0.28, 0.0, 0.0], dtype=torch.float64))).clone().requires_grad_(True)
        radius = torch.tensor([0.015, 0.02], dtype=torch.float64)
        axes = torch.tensor([[0.04, 0.03, 0.02]], dtype=torch.float64)

        def image(p0, u, m, eye):
            return shader(Capsules(p0, u, radius), Ellipsoids(m, eye, axes), cam.rays, pixel_angle=cam.pixel_angle,
                          near=cam.near)

        assert torch.autograd.gradcheck(image, (p0, u, m, eye))


def test_behind_the_camera_is_finite_and_invisible():
    cam = PinholeCamera().double()
    shader = SoftSilhouetteShader()
    kw = dict(pixel_angle=cam.pixel_angle, near=cam.near)
    # One capsule entirely behind the camera, one crossing the camera plane 5 cm to its left
    # (it leaves the field of view at x = 0.04 / tan(30.45 deg) = 0.068 m).
    start = torch.tensor([[[-0.2, 0.0, 0.0], [-0.1, 0.05, 0.0]]], dtype=torch.float64, requires_grad=True)
    axis = torch.tensor([[[0.0, 0.05, 0.0], [0.4, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    radius = torch.tensor([0.02, 0.01], dtype=torch.float64)
    cov = shader.coverage(Capsules(start, axis, radius), no_ellipsoids(), cam.rays, **kw)
    cov.sum().backward()
    assert torch.isfinite(cov).all() and torch.isfinite(start.grad).all() and torch.isfinite(axis.grad).all()
    assert start.grad.abs().sum() > 0
    behind = Capsules(start[:, :1].detach(), axis[:, :1].detach(), radius[:1])
    assert shader.coverage(behind, no_ellipsoids(), cam.rays, **kw).max() < 1e-6
    # The crossing capsule shows exactly its part in front of the camera.
    front = camera_frame_capsule((0.03, 0.05, 0.0), (0.3, 0.05, 0.0), 0.01)
    crossing = shader.coverage(Capsules(start[:, 1:].detach(), axis[:, 1:].detach(), radius[1:]), no_ellipsoids(),
                               cam.rays, **kw)
    assert crossing.max() > 0.99
    assert torch.allclose(crossing, shader.coverage(front, no_ellipsoids(), cam.rays, **kw), atol=1e-3)


def test_model_pose_behind_camera_or_out_of_view_is_finite(model):
    mu = torch.tensor([STRADDLING_POSE, BEHIND_POSE], requires_grad=True)
    caps, _ = model.primitives(model.kinematics(mu.detach()).links)
    x0, x1 = caps.start[..., 0], (caps.start + caps.axis)[..., 0]
    assert ((x0 < 0) != (x1 < 0)).any(1)[0] and (torch.maximum(x0, x1) < 0).all(1)[1]
    image = model(mu)
    ((image - 0.5) ** 2).sum().backward()
    assert torch.isfinite(image).all() and torch.isfinite(mu.grad).all()
    assert model.coverage(mu.detach())[1].max() < 1e-3  # nothing in view


def test_batch_independence_and_chunking(model):
    mu = torch.tensor(gaussian_poses(11, 4), dtype=torch.float32)
    batch = model(mu)
    for i in range(len(mu)):
        assert torch.allclose(batch[i:i + 1], model(mu[i:i + 1]), atol=1e-5)
    chunked = SilhouetteModel(shader=SoftSilhouetteShader(ShaderSettings(batch_chunk=3, recompute=True)))
    assert torch.allclose(chunked(mu), batch, atol=1e-5)


def test_tile_culling_changes_nothing():
    """Culling (from 4 images per chunk) skips only tiles whose logits are clamped: the images and
    gradients equal those of computing every primitive on every pixel (chunks of one image)."""
    from renderers import soft_silhouette

    poses = np.concatenate([gaussian_poses(10, 8), [STRADDLING_POSE, BEHIND_POSE]])
    target = torch.linspace(0, 1, 56 * 80, dtype=torch.float64).reshape(1, 1, 56, 80)
    results = []
    for settings in ({"batch_chunk": 1}, {}, {"tile_size": 4}, {"tile_size": 16, "recompute": True}):
        m = SilhouetteModel(shader=SoftSilhouetteShader(ShaderSettings(**settings))).double()
        mu = torch.tensor(poses, requires_grad=True)
        image = m(mu)
        ((image - target) ** 2).sum().backward()
        results.append((image.detach(), mu.grad))
    for image, grad in results[1:]:
        assert torch.allclose(image, results[0][0], rtol=0, atol=1e-12)
        assert torch.allclose(grad, results[0][1], rtol=1e-9, atol=1e-7)  # clamped logits: < 1e-8
    # ... and culling does skip most of the work.
    m = SilhouetteModel().double()
    mu = torch.tensor(poses)
    caps, ells = m.primitives(m.kinematics(mu).links)
    tiles = m.shader._ray_layouts(m.camera.rays, torch.float64).tiled
    s = m.shader.settings
    k = soft_silhouette._Constants(s.sharpness / m.camera.pixel_angle, m.camera.near, s.depth_softness,
                                   s.background, s.arm, s.batch_chunk, s.recompute)
    x = soft_silhouette._Inputs(caps.start, caps.axis, ells.to_unit, ells.eye, caps.radius, ells.semi_axes.square())
    kept = soft_silhouette._capsule_selection(x, tiles, k, cull=True)[0].index[0].numel()
    assert kept < 0.5 * caps.start.shape[0] * caps.start.shape[1] * tiles.centre.shape[1]


def test_shader_gradcheck_with_culling():
    m = small_model(sharpness=3.0, tile_size=4)
    mu = torch.tensor(gaussian_poses(4, 9), requires_grad=True)
    assert torch.autograd.gradcheck(m, (mu,), eps=1e-6, atol=1e-7, rtol=1e-4)


# -- model ----------------------------------------------------------------------------------------

def test_model_gradcheck_float64():
    for settings in ({"sharpness": 1.0}, {"sharpness": 2.0, "batch_chunk": 1}):
        m = small_model(**settings)
        mu = torch.tensor(gaussian_poses(2, 5), requires_grad=True)
        assert torch.autograd.gradcheck(m, (mu,), eps=1e-6, atol=1e-7, rtol=1e-4)


class ComposedShader(SoftSilhouetteShader):
    """A shader whose class overrides forward: the model takes the composed path through it."""

    def forward(self, *args, **kwargs):
        return super().forward(*args, **kwargs)


def _fused_and_composed(fused, composed, poses, *, seed):
    """(image, gradient, autograd node name) of the two models on the same poses and a seeded
    target (16x12 grid), asserting the images and gradients agree to float32 rounding."""
    target = torch.rand(len(poses), 1, 12, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    out = []
    for m in (fused, composed):
        mu = torch.tensor(poses, requires_grad=True)
        image = m(mu)
        ((image - target) ** 2).sum().backward()
        out.append((image.detach(), mu.grad, image.grad_fn.next_functions[0][0].name()))  # under the view
    assert torch.allclose(out[0][0], out[1][0], rtol=0, atol=1e-6)
    assert torch.allclose(out[0][1], out[1][1], rtol=0, atol=1e-6 * out[1][1].abs().max().item())
    return out


def test_one_node_render_equals_the_composed_parts():
    """The model renders through its parts' kernels in one autograd node; a subclassed part
    (here a shader that overrides forward) takes the composed path. Same image and gradient up to
    the float32 rounding of the constants (the buffers are float32 before `.double()`): the fused
    path places the solids from the joints' frames with constants folded in float64 and takes
    the joints' rigid-motion derivatives, the composed one multiplies the link transforms and
    takes the chain rule through them."""
    fused = small_model(sharpness=2.0)
    composed = SilhouetteModel(camera=fused.camera, shader=ComposedShader(fused.shader.settings)).double()
    out = _fused_and_composed(fused, composed, gaussian_poses(3, 8), seed=0)
    assert "Render" in out[0][2] and "Render" not in out[1][2]
    assert out[0][1].abs().max() > 1e-3


def test_image_error_gradient_matches_central_differences():
    m = SilhouetteModel().double()
    poses = torch.tensor(gaussian_poses(2, 6))
    target = m(poses[1:]).detach()
    mu = poses[:1] + 0.02

    def error(x):
        return ((m(x) - target) ** 2).mean()

    x = mu.clone().requires_grad_(True)
    error(x).backward()
    h = 1e-5
    fd = torch.stack([(error(mu + h * e) - error(mu - h * e)) / (2 * h) for e in torch.eye(4, dtype=mu.dtype)])
    assert torch.allclose(x.grad[0], fd, rtol=1e-4, atol=1e-9), (x.grad, fd)
    assert x.grad.abs().max() > 1e-4


def test_model_matches_world_segmentation(world):
    import cv2

    model = SilhouetteModel()
    ious, maes = [], []
    rng = np.random.default_rng(7)
    while len(ious) < 20:
        q = np.clip(rng.multivariate_normal(NAO_GAUSSIAN_MEAN, NAO_GAUSSIAN_COV), world.lower, world.upper)
        obs = world.reset(q)
        if world.arm_coverage() <= 0.04:
            continue
        ref = cv2.resize(world.segmentation().astype(np.float32), (80, 60))[2:58] >= 0.5
        mu = torch.tensor(q[None], dtype=torch.float32)
        with torch.no_grad():
            mine = model.coverage(mu)[0, 0].numpy() >= 0.5
            maes.append(np.abs(model(mu)[0].numpy() - obs).mean())
        ious.append((mine & ref).sum() / (mine | ref).sum())
    assert np.mean(ious) >= 0.95 and np.min(ious) >= 0.85, ious
    assert np.mean(maes) < 0.02


def test_float32_and_float64_agree(model):
    mu = torch.tensor(gaussian_poses(3, 8))
    assert torch.allclose(model(mu.float()).double(), SilhouetteModel().double()(mu), atol=2e-4)
    assert model(mu).dtype == torch.float64


def test_sharpness_schedule_blurs():
    schedule = SharpnessSchedule(start=0.5, end=4.0, steps=10)
    values = [schedule.at(i) for i in range(12)]
    assert values[0] == pytest.approx(0.5) and values[10] == values[11] == pytest.approx(4.0)
    assert all(a < b for a, b in zip(values[:10], values[1:11]))
    m = SilhouetteModel()
    mu = torch.tensor(gaussian_poses(1, 9), dtype=torch.float32)
    sharp = m.coverage(mu)
    m.set_sharpness(schedule.at(0))
    blurred = m.coverage(mu)

    def soft(c):
        return ((c > 0.05) & (c < 0.95)).sum()

    assert soft(blurred) > 3 * soft(sharp)
    with pytest.raises(ValueError, match="Expected step"):
        schedule.at(-1)


def test_bad_inputs(model):
    with pytest.raises(ValueError, match="Expected mu of shape"):
        model(torch.zeros(2, 5))
    with pytest.raises(ValueError, match="finite"):
        model(torch.full((1, 4), float("inf")))
    with pytest.raises(ValueError, match="dtype"):
        model(torch.zeros(1, 4, dtype=torch.int64))
    for bad in ({"sharpness": 0.0}, {"arm": 1.5}, {"depth_softness": -1.0}, {"batch_chunk": 0}):
        with pytest.raises(ValueError, match="Expected"):
            ShaderSettings(**bad)
    with pytest.raises(ValueError, match="Expected kinematics expressed in its camera frame"):
        SilhouetteModel(kinematics=ArmKinematics(read_geometry().links))
    shader = SoftSilhouetteShader()
    caps = camera_frame_capsule((0.3, 0, 0), (0.3, 0.1, 0), 0.02)
    with pytest.raises(ValueError, match="Expected rays"):
        shader(caps, no_ellipsoids(), torch.zeros(4, 3), pixel_angle=0.01, near=0.01)
    with pytest.raises(ValueError, match="Expected capsules"):
        shader(Capsules(caps.start, caps.axis, torch.ones(3)), no_ellipsoids(), torch.zeros(2, 2, 3),
               pixel_angle=0.01, near=0.01)


def test_registry_and_lazy_imports():
    from pixelai import load_forward_model
    import renderers

    assert isinstance(load_forward_model("silhouette"), renderers.SilhouetteModel)
    code = ("import sys, torch; from renderers.silhouette_model import SilhouetteModel; "
            "SilhouetteModel()(torch.zeros(1, 4)); assert 'pybullet' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(model):
    mu = torch.tensor(gaussian_poses(4, 10), dtype=torch.float32, requires_grad=True)
    cuda = SilhouetteModel().cuda()
    mu_cuda = mu.detach().cuda().requires_grad_(True)
    out, out_cuda = model(mu), cuda(mu_cuda)
    assert torch.allclose(out, out_cuda.cpu(), atol=1e-5)
    out.sum().backward()
    out_cuda.sum().backward()
    assert torch.allclose(mu.grad, mu_cuda.grad.cpu(), rtol=1e-3, atol=1e-4)


def test_fused_path_places_solids_on_constant_frames():
    """Solids on a link no joint moves (here an extra sphere and ellipsoid on the torso) hang
    from the fused path's appended identity frame: same image and gradient as the composed path."""
    from dataclasses import replace

    from renderers.urdf_geometry import Ellipsoid, Sphere

    base = read_geometry()
    extra = replace(base, spheres=base.spheres + (Sphere("torso", (0.05, 0.10, 0.05), 0.04),),
                    ellipsoids=base.ellipsoids + (Ellipsoid("torso", (0.06, 0.08, 0.02), ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
                                                            (0.03, 0.02, 0.02), False),))
    grid = PixelGrid(16, 12, 0, 12, frame=(16, 12))
    settings = ShaderSettings(sharpness=2.0)
    fused = SilhouetteModel(geometry=extra, camera=PinholeCamera(grid=grid),
                            shader=SoftSilhouetteShader(settings)).double()
    composed = SilhouetteModel(geometry=extra, camera=PinholeCamera(grid=grid), shader=ComposedShader(settings)).double()
    assert fused._fixed_anchor
    _fused_and_composed(fused, composed, gaussian_poses(3, 5), seed=1)
