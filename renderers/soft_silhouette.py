"""A differentiable soft silhouette of capsules and ellipsoids, seen along a grid of camera rays.

For every pixel ray d (unit, camera frame) and primitive the shader computes the signed distance
sd (metres) between the ray's line and the primitive's surface and the depth t (metres along the
ray) of the line's closest point:

- capsule (a sphere is a capsule of zero length): exact line-to-segment distance minus the
  radius, from the closed-form closest points of the line and the clamped segment;
- ellipsoid: the ray is mapped into the ellipsoid's unit-sphere space, where its distance to
  the centre is d_u (d_u = 1 exactly on the silhouette); sd = (d_u - 1) |A p| / d_u scales it
  back, with A p the closest point mapped back to metres (a smooth approximation off the edge).

A closest point dp short of the near plane counts as dp^2 / depth_softness further away, so
primitives behind the camera fade out smoothly with finite values and gradients (and a closest
point behind the camera is never the one that covers a pixel). Coverage of one primitive:
c = sigmoid(-sharpness * sd / (t * pixel_angle)), the distance in pixels at that depth.
Coverages combine as 1 - prod_k (1 - c_k); intensity = background + (arm - background) * coverage.

The per-pixel work is one torch.autograd.Function with a hand-written backward pass, vectorised
over (batch, primitive, pixel) and worked through in batch chunks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch

# Measured from the world's own renders (NaoWorld at its standard 160x120 resolution,
# preprocessed; 32 in-view poses, seed 1) by `python experiments/silhouette_vs_world.py --calibrate`.
WORLD_BACKGROUND = 0.607843  # mean observation where no arm pixel reaches (155 / 255)
WORLD_ARM = 0.130636  # mean observation over pixels fully inside the (shaded) arm
WORLD_SHARPNESS = 4.5  # the sharpness of the grid 2..8 with the least mean squared image error


@dataclass(frozen=True)
class ShaderSettings:
    """Settings of SoftSilhouetteShader.

    sharpness: logit slope of the coverage per pixel of distance to the silhouette's edge
        (about 4 matches the one-pixel ramp of the 2x2-averaged frame; smaller is blurrier).
    background, arm: grey levels in [0, 1] of the background and of the arm.
    depth_softness: length (m) of the depth penalty: a closest point dp short of the near
        plane counts as dp^2 / depth_softness further from the primitive.
    batch_chunk: images computed together (the result does not depend on it).
    recompute: if True, the backward pass recomputes the per-pixel planes chunk by chunk
        instead of keeping them from the forward pass: slower, but memory stays bounded by
        the chunk (about 1 MB per image is kept otherwise).
    """

    sharpness: float = WORLD_SHARPNESS
    background: float = WORLD_BACKGROUND
    arm: float = WORLD_ARM
    depth_softness: float = 0.001
    batch_chunk: int = 16
    recompute: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.sharpness) and self.sharpness > 0):
            raise ValueError(f"Expected sharpness > 0; got {self.sharpness}")
        for name in ("background", "arm"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"Expected {name} grey in [0, 1]; got {value}")
        if not (math.isfinite(self.depth_softness) and self.depth_softness > 0):
            raise ValueError(f"Expected depth_softness > 0 (m); got {self.depth_softness}")
        if not (isinstance(self.batch_chunk, int) and self.batch_chunk >= 1):
            raise ValueError(f"Expected batch_chunk an int >= 1; got {self.batch_chunk!r}")
        if not isinstance(self.recompute, bool):
            raise ValueError(f"Expected recompute a bool; got {self.recompute!r}")


@dataclass(frozen=True)
class SharpnessSchedule:
    """Coarse to fine: sharpness grows geometrically from `start` to `end` over `steps` steps.

    A blurrier silhouette reaches further, so image-error gradients pull from further away:
    call ``model.set_sharpness(schedule.at(step))`` before each inference step.
    """

    start: float = 0.5
    end: float = WORLD_SHARPNESS
    steps: int = 500

    def __post_init__(self):
        if not (self.start > 0 and self.end > 0 and self.steps >= 1):
            raise ValueError(f"Expected start > 0, end > 0 and steps >= 1; got {self}")

    def at(self, step: int) -> float:
        """Sharpness at `step` (0-based); `end` from `steps` on."""
        if step < 0:
            raise ValueError(f"Expected step >= 0; got {step}")
        frac = min(step / self.steps, 1.0)
        return self.start * (self.end / self.start) ** frac


class Capsules(NamedTuple):
    """Capsules in the camera frame: segment start (B, K, 3) and start-to-end vector (B, K, 3)
    in metres, radius (K,) in metres. A sphere has a zero vector."""

    start: torch.Tensor
    axis: torch.Tensor
    radius: torch.Tensor


class Ellipsoids(NamedTuple):
    """Ellipsoids as affine maps from the camera frame to their unit-sphere space.

    to_unit: (B, E, 3, 3) linear part (camera-frame vector -> unit-space vector);
    eye: (B, E, 3) the camera centre in unit-sphere space;
    semi_axes: (E, 3) metres, in the order of the unit-space axes.
    """

    to_unit: torch.Tensor
    eye: torch.Tensor
    semi_axes: torch.Tensor


_EPS_DEN = 1e-12  # m^2: below it a capsule's axis is parallel to the ray (or it is a sphere)
_EPS_SQ = 1e-14  # m^2 (or unit-space^2): floor under squared distances before the square root
_MAX_LOGIT = 40.0


class _Constants(NamedTuple):
    """Scalars of one shader call: logit slope (1/m at 1 m depth), near plane and depth
    penalty length (m), background and arm grey, batch chunk, recompute flag."""

    slope: float
    near: float
    softness: float
    background: float
    arm: float
    chunk: int
    recompute: bool


class _Inputs(NamedTuple):
    """Per-image inputs of the kernel (leading dimension n), the constant solids and the rays."""

    p0: torch.Tensor  # (n, K, 3) capsule starts
    u: torch.Tensor  # (n, K, 3) capsule axes
    m: torch.Tensor  # (n, E, 3, 3) camera frame -> ellipsoid unit space
    eye: torch.Tensor  # (n, E, 3) camera centre in unit space
    radius: torch.Tensor  # (K,)
    axes2: torch.Tensor  # (E, 3) squared semi-axes
    d_t: torch.Tensor  # (3, P) unit ray directions

    def rows(self, sl: slice) -> "_Inputs":
        return self._replace(p0=self.p0[sl], u=self.u[sl], m=self.m[sl], eye=self.eye[sl])


def _planes(x: _Inputs, k: _Constants) -> dict:
    """Everything per pixel for n images: logits z, depths t and 1 - coverage (n, K + E, P),
    with the intermediates the backward pass reuses. The first K planes are the capsules."""
    n, nk, ne = x.p0.shape[0], x.p0.shape[1], x.eye.shape[1]
    n_pix = x.d_t.shape[1]
    z = x.p0.new_empty(n, nk + ne, n_pix)  # holds the signed distance sd (m) until the logit
    t = torch.empty_like(z)
    f = (x.u * x.p0).sum(-1, keepdim=True)  # (n, K, 1)
    c = (x.u * x.u).sum(-1, keepdim=True)
    pp = (x.p0 * x.p0).sum(-1, keepdim=True)
    eb = torch.cat([x.p0, x.u], dim=1) @ x.d_t
    e, b = eb[:, :nk], eb[:, nk:]  # d.p0, d.u
    # Capsules: the line t d against the segment p0 + s u. The optimal s minimises
    # |p0 + s u|^2 - (e + s b)^2 on [0, 1]; then t = e + s b and the squared distance is
    # |p0 + s u|^2 - t^2. (The closest points with t < 0 are removed by the depth penalty.)
    den = torch.addcmul(c, b, b, value=-1).clamp_min_(_EPS_DEN)  # |u x d|^2
    s_raw = torch.addcmul(-f, b, e).div_(den)
    s = s_raw.clamp(0.0, 1.0)
    tc = torch.addcmul(e, s, b, out=t[:, :nk])
    d2 = torch.addcmul(pp, s, torch.addcmul(2 * f, s, c)).addcmul_(tc, tc, value=-1)
    dist = d2.clamp_min_(_EPS_SQ).sqrt_()
    torch.sub(dist, x.radius[:, None], out=z[:, :nk])
    # Ellipsoids: in unit space the ray is o + t D (D = M d), closest to the centre at
    # t = -o.D / D.D, in pc = o + t D: unit distance du = |pc|, and metric = |diag(axes) pc|
    # maps it back to metres (sums of squares, free of cancellation).
    dd = x.m @ x.d_t  # (n, E, 3, P)
    o = x.eye[..., None]
    h = (dd * dd).sum(2)
    te = torch.div((o * dd).sum(2), h, out=t[:, nk:]).neg_()
    pc = torch.addcmul(o, te[:, :, None], dd)
    pc2 = pc * pc
    du = pc2.sum(2).clamp_min_(_EPS_SQ).sqrt_()
    metric = (pc2 * x.axes2[..., None]).sum(2).clamp_min_(_EPS_SQ).sqrt_()
    torch.sub(metric, metric / du, out=z[:, nk:])
    # Depth: a closest point short of the near plane by dp counts as dp^2 / softness further
    # away, which removes primitives behind the camera smoothly (C1 in t).
    t_safe = t.clamp_min(k.near)
    dp = t_safe - t
    z.addcmul_(dp, dp, value=1.0 / k.softness)
    # Coverage: sigmoid of the distance in pixels at the closest point's depth. Logits beyond
    # +-_MAX_LOGIT change nothing (sigmoid' < 1e-17) but would take the sigmoid's slow path.
    z.mul_(-k.slope).div_(t_safe).clamp_(-_MAX_LOGIT, _MAX_LOGIT)
    s1 = torch.sigmoid(z)
    keep = torch.rsub(s1, 1.0).clamp_min_(torch.finfo(s1.dtype).eps)  # 1 - c_k, > 0 for the product rule
    return dict(e=e, b=b, den=den, s_raw=s_raw, s=s, dist=dist, dd=dd, h=h, pc=pc, du=du, metric=metric,
                t=t, t_safe=t_safe, dp=dp, z=z, s1=s1, keep=keep, keep_all=keep.prod(1))


def _image(keep_all: torch.Tensor, k: _Constants) -> torch.Tensor:
    return (1 - keep_all).mul_(k.arm - k.background).add_(k.background)


def _chunk_backward(grad_image: torch.Tensor, x: _Inputs, k: _Constants, q: dict):
    """Gradients of the loss with respect to p0, u, m and eye of n images, given their planes
    q from _planes."""
    nk = x.p0.shape[1]
    kappa = k.slope
    # Product rule through 1 - prod_k (1 - c_k), then the sigmoid: g_zt = d loss / d z / t_safe.
    g_keep = (grad_image * (k.arm - k.background)).mul_(q["keep_all"])[:, None] / q["keep"]
    t, t_safe, z = q["t"], q["t_safe"], q["z"]
    g_zt = g_keep.mul_(q["s1"]).mul_(q["keep"]).div_(t_safe)
    # z = -kappa (sd + dp^2 / softness) / t_safe: d z / d sd = -kappa / t_safe and
    # d z / d t = -z / t_safe [t > near] + 2 kappa dp / (softness t_safe).
    beyond = torch.gt(t, k.near, out=torch.empty_like(t))
    g_t = (g_zt * z).mul_(beyond).neg_().addcmul_(g_zt, q["dp"], value=2 * kappa / k.softness)
    # Capsules, with g2 = d loss / d d2 = -kappa / 2 * h2. By the envelope theorem d2 does not
    # change with s at the optimum (or s is clamped), so only t = e + s b carries d s, and
    # s = (b e - f) / den where it is not clamped.
    s, e, b = q["s"], q["e"], q["b"]
    tc, g_tc = t[:, :nk], g_t[:, :nk]
    h2 = g_zt[:, :nk] / q["dist"]
    active = torch.eq(s, q["s_raw"], out=torch.empty_like(s))  # 0 < s < 1
    a = (g_tc * b).mul_(active).div_(q["den"])
    base = torch.addcmul(g_tc, tc, h2, value=kappa)  # d loss / d e with s fixed
    g_e = torch.addcmul(base, a, b)
    g_b = base.mul_(s).addcmul_(a, torch.addcmul(e, b, s, value=2))
    g_f = -torch.addcmul(a, s, h2, value=kappa).sum(-1, keepdim=True)  # d loss / d (u.p0), (n, K, 1)
    g_c = -torch.addcmul(a, s, h2, value=kappa / 2).mul_(s).sum(-1, keepdim=True)  # ... / d (u.u)
    g_pp = h2.sum(-1, keepdim=True).mul_(-kappa / 2)  # ... / d (p0.p0)
    d = x.d_t.T
    grad_p0 = torch.addcmul(g_e @ d, g_f, x.u).addcmul_(g_pp, x.p0, value=2)
    grad_u = torch.addcmul(g_b @ d, g_f, x.p0).addcmul_(g_c, x.u, value=2)
    # Ellipsoids: sd = metric (1 - 1 / du) with du^2 = |pc|^2, metric^2 = |diag(axes) pc|^2,
    # pc = o + t D, t = -o.D / h, h = D.D, D = M d; and d loss / d sd = -kappa g_zt.
    te, du, metric, pc, dd, h = t[:, nk:], q["du"], q["metric"], q["pc"], q["dd"], q["h"]
    g_se = g_zt[:, nk:] * -kappa
    g_du2 = g_se * metric * 0.5 / (du * du * du)
    g_m2 = g_se * (1 - 1 / du) * 0.5 / metric
    g_pc = torch.addcmul(g_du2[:, :, None], g_m2[:, :, None], x.axes2[..., None]).mul_(pc).mul_(2)
    r = (g_t[:, nk:] + (g_pc * dd).sum(2)).div_(h)[:, :, None]  # d loss / d t over h
    o = x.eye[..., None]
    g_dd = (te[:, :, None] * g_pc).sub_(r * o).sub_(2 * r * te[:, :, None] * dd)
    grad_m = g_dd @ d  # (n, E, 3, 3)
    grad_eye = (g_pc - r * dd).sum(-1)
    return grad_p0, grad_u, grad_m, grad_eye


class _SoftSilhouette(torch.autograd.Function):
    """Intensity (B, P) of capsules and ellipsoids, with a hand-written backward pass.

    The batch is worked through in chunks. The per-pixel planes of each chunk are kept for
    the backward pass, or (k.recompute, or no gradient needed) dropped and recomputed there.
    Per-pixel derivatives become gradients of the primitives' parameters through a few
    matrix products.
    """

    @staticmethod
    def forward(ctx, p0, u, m, eye, radius, axes2, d_t, k: _Constants):
        x = _Inputs(p0, u, m, eye, radius, axes2, d_t)
        ctx.save_for_backward(*x)
        ctx.constants = k
        keep = any(ctx.needs_input_grad) and not k.recompute
        images, ctx.planes = [], []
        for i in range(0, max(p0.shape[0], 1), k.chunk):  # an empty batch makes one empty chunk
            q = _planes(x if p0.shape[0] <= k.chunk else x.rows(slice(i, i + k.chunk)), k)
            images.append(_image(q["keep_all"], k))
            if keep:
                ctx.planes.append(q)
        return images[0] if len(images) == 1 else torch.cat(images)

    @staticmethod
    def backward(ctx, grad_image):
        x = _Inputs(*ctx.saved_tensors)
        k = ctx.constants
        parts = []
        for j, i in enumerate(range(0, max(x.p0.shape[0], 1), k.chunk)):
            xi = x if x.p0.shape[0] <= k.chunk else x.rows(slice(i, i + k.chunk))
            q = ctx.planes[j] if ctx.planes else _planes(xi, k)
            parts.append(_chunk_backward(grad_image[i:i + k.chunk], xi, k, q))
        ctx.planes = None
        grads = parts[0] if len(parts) == 1 else [torch.cat(p) for p in zip(*parts)]
        return (*grads, None, None, None, None)


def _unit_directions(rays: torch.Tensor) -> torch.Tensor:
    """Rays (H, W, 3) -> unit directions (3, P), P = H * W, normalised again in the rays' dtype
    (the capsule distances need |d| = 1)."""
    d = rays.reshape(-1, 3)
    return (d / d.norm(dim=-1, keepdim=True)).T.contiguous()


class SoftSilhouetteShader(torch.nn.Module):
    """Soft coverage and intensity of capsules and ellipsoids along camera rays.

    forward(capsules, ellipsoids, rays, *, pixel_angle, near) -> (B, H, W) intensity in [0, 1],
    where rays are (H, W, 3) unit vectors in the camera frame, pixel_angle (rad) the angle one
    pixel subtends and near (m) the camera's near plane. `coverage(...)` takes the same
    arguments and gives the (B, H, W) coverage in [0, 1]. Differentiable in the primitives'
    poses (capsules.start, .axis; ellipsoids.to_unit, .eye), also in float64 for gradcheck.
    """

    def __init__(self, settings: ShaderSettings | None = None):
        super().__init__()
        self.settings = settings or ShaderSettings()
        self._directions = None  # (key of the rays, their unit directions (3, P)), reused between calls

    def set_sharpness(self, sharpness: float) -> None:
        """Change the sharpness (e.g. from a SharpnessSchedule)."""
        self.settings = replace(self.settings, sharpness=float(sharpness))

    def _ray_directions(self, rays: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        if rays.ndim != 3 or rays.shape[-1] != 3:
            raise ValueError(f"Expected rays of shape (H, W, 3); got {tuple(rays.shape)}")
        key = (rays.data_ptr(), rays._version, rays.shape, rays.device, dtype)
        if self._directions is None or self._directions[0] != key:
            self._directions = (key, _unit_directions(rays.detach().to(dtype)))
        return self._directions[1]

    def _shade(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, pixel_angle: float,
               near: float, background: float, arm: float) -> torch.Tensor:
        p0, u, radius = capsules
        m, eye, axes = ellipsoids
        if p0.ndim != 3 or p0.shape[-1] != 3 or u.shape != p0.shape or radius.shape != p0.shape[1:2]:
            raise ValueError("Expected capsules with start and axis (B, K, 3) and radius (K,); got "
                             f"{tuple(p0.shape)}, {tuple(u.shape)}, {tuple(radius.shape)}")
        b, e = p0.shape[0], eye.shape[1]
        if m.shape != (b, e, 3, 3) or eye.shape != (b, e, 3) or axes.shape != (e, 3):
            raise ValueError("Expected ellipsoids with to_unit (B, E, 3, 3), eye (B, E, 3), semi_axes (E, 3); got "
                             f"{tuple(m.shape)}, {tuple(eye.shape)}, {tuple(axes.shape)}")
        d_t = self._ray_directions(rays, p0.dtype)
        s = self.settings
        k = _Constants(s.sharpness / pixel_angle, float(near), s.depth_softness, background, arm, s.batch_chunk,
                       s.recompute)
        image = _SoftSilhouette.apply(p0, u, m, eye, radius, axes.square(), d_t, k)
        return image.reshape(b, *rays.shape[:2])

    def coverage(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, *,
                 pixel_angle: float, near: float) -> torch.Tensor:
        return self._shade(capsules, ellipsoids, rays, pixel_angle, near, 0.0, 1.0)

    def forward(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, *,
                pixel_angle: float, near: float) -> torch.Tensor:
        s = self.settings
        return self._shade(capsules, ellipsoids, rays, pixel_angle, near, s.background, s.arm)
