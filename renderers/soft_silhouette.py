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
and worked through in batch chunks. Capsules are culled by square tiles of pixels: a capsule is
skipped on a tile where a bound proves every logit is clamped at -40 (coverage < 1e-17), so the
result is the same as computing every pixel; an arm covers a quarter of the image or less.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch

from pixelai.number_checks import check_number_fields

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
    batch_chunk: images computed together (the result does not depend on it; 64 is fastest
        for large batches on a 2-core CPU, and chunks of 4 or more images are culled).
    recompute: if True, the backward pass recomputes the per-pixel planes chunk by chunk
        instead of keeping them from the forward pass: slower, but memory stays bounded by
        the chunk (about 0.5 MB per image is kept otherwise).
    tile_size: side (pixels) of the square tiles capsules are culled by (the result does not
        depend on it; 8 is fastest at 56x80).
    """

    sharpness: float = WORLD_SHARPNESS
    background: float = WORLD_BACKGROUND
    arm: float = WORLD_ARM
    depth_softness: float = 0.001
    batch_chunk: int = 64
    recompute: bool = False
    tile_size: int = 8

    def __post_init__(self):
        check_number_fields(self)
        if not (math.isfinite(self.sharpness) and self.sharpness > 0):
            raise ValueError(f"Expected sharpness > 0; got {self.sharpness}")
        for name in ("background", "arm"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"Expected {name} grey in [0, 1]; got {value}")
        if not (math.isfinite(self.depth_softness) and self.depth_softness > 0):
            raise ValueError(f"Expected depth_softness > 0 (m); got {self.depth_softness}")
        for name in ("batch_chunk", "tile_size"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"Expected {name} an int >= 1; got {value!r}")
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
        check_number_fields(self)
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


class _Tiles(NamedTuple):
    """The pixel rays in square tiles of S slots, laid out tile after tile (P' = T * S slots).

    d: (3, P') unit directions in tiled order (a tile cut by the image's edge repeats its first
    ray in its spare slots); centre: (3, T) unit centre rays; spread: (1, T) the largest chord
    |d - centre| over a tile's rays; slot: (P,) where each pixel of the image sits in tiled
    order, or None when one tile is the whole image (then the order is the image's); size: S.
    """

    d: torch.Tensor
    centre: torch.Tensor
    spread: torch.Tensor
    slot: torch.Tensor | None
    size: int


class _Layouts(NamedTuple):
    """The rays in culling tiles (chunks of _CULL_FROM images or more) and as one tile of the
    whole image in its own order (smaller chunks, computed densely: no reordering)."""

    tiled: _Tiles
    whole: _Tiles


def _make_tiles(rays: torch.Tensor, size: int, dtype: torch.dtype) -> _Tiles:
    """Rays (H, W, 3) -> their _Tiles of size x size pixels (at most the image), in `dtype`."""
    h, w = rays.shape[:2]
    th, tw = min(size, h), min(size, w)
    d = rays.detach().reshape(-1, 3).double()
    d = d / d.norm(dim=-1, keepdim=True)
    pixels, slot = [], torch.empty(h * w, dtype=torch.long)
    for r in range(0, h, th):
        for c in range(0, w, tw):
            rows = torch.arange(r, min(r + th, h))
            tile = (rows[:, None] * w + torch.arange(c, min(c + tw, w))).reshape(-1)
            slot[tile] = len(pixels) * th * tw + torch.arange(len(tile))
            pixels.append(torch.cat([tile, tile[:1].expand(th * tw - len(tile))]))
    per_tile = d[torch.stack(pixels)].transpose(1, 2)  # (T, 3, S)
    centre = per_tile.mean(-1)
    centre = centre / centre.norm(dim=-1, keepdim=True)
    spread = (per_tile - centre[..., None]).norm(dim=1).amax(-1)
    return _Tiles(per_tile.transpose(0, 1).reshape(3, -1).to(dtype).contiguous(), centre.T.to(dtype).contiguous(),
                  spread.to(dtype)[None], None if (th, tw) == (h, w) else slot.to(rays.device), th * tw)


class _Inputs(NamedTuple):
    """Per-image inputs of the kernel (leading dimension n) and the constant solids."""

    p0: torch.Tensor  # (n, K, 3) capsule starts
    u: torch.Tensor  # (n, K, 3) capsule axes
    m: torch.Tensor  # (n, E, 3, 3) camera frame -> ellipsoid unit space
    eye: torch.Tensor  # (n, E, 3) camera centre in unit space
    radius: torch.Tensor  # (K,)
    axes2: torch.Tensor  # (E, 3) squared semi-axes

    def rows(self, sl: slice) -> "_Inputs":
        return self._replace(p0=self.p0[sl], u=self.u[sl], m=self.m[sl], eye=self.eye[sl])


def _segment_distance(e, b, f, c, pp, radius, out: tuple | None = None) -> dict:
    """Signed distance sd between lines t d and capsules p0 + s u (s in [0, 1]) of radius r,
    and the depth t of the line's closest point, from the products e = d.p0, b = d.u
    (per pixel) and f = u.p0, c = u.u, pp = p0.p0, radius (per capsule, broadcast against e).

    The optimal s minimises |p0 + s u|^2 - (e + s b)^2 on [0, 1]; then t = e + s b and the
    squared distance is |p0 + s u|^2 - t^2. Returns sd, t and the intermediates of the backward
    pass. (The closest points with t < 0 are removed by the depth penalty of _logits.)
    `out`: tensors (sd, t) to write sd and t into.
    """
    sd_out, t_out = out or (None, None)
    den = torch.addcmul(c, b, b, value=-1).clamp_min_(_EPS_DEN)  # |u x d|^2
    s_raw = torch.addcmul(-f, b, e).div_(den)
    s = s_raw.clamp(0.0, 1.0)
    t = torch.addcmul(e, s, b, out=t_out)
    d2 = torch.addcmul(pp, s, torch.addcmul(2 * f, s, c)).addcmul_(t, t, value=-1)
    dist = d2.clamp_min_(_EPS_SQ).sqrt_()
    return dict(sd=torch.sub(dist, radius, out=sd_out), t=t, e=e, b=b, den=den, s_raw=s_raw, s=s, dist=dist)


def _segment_distance_backward(g_sd, g_t, q: dict):
    """d loss / d (e, b) per pixel and d loss / d (f, c, pp) per pixel (to be summed), given
    d loss / d sd and d loss / d t. By the envelope theorem d2 does not change with s at the
    optimum (or s is clamped), so only t = e + s b carries d s, and s = (b e - f) / den where
    it is not clamped."""
    s, e, b, t = q["s"], q["e"], q["b"], q["t"]
    g_d2 = g_sd / (2 * q["dist"])
    active = torch.eq(s, q["s_raw"], out=torch.empty_like(s))  # 0 < s < 1
    a = (g_t * b).mul_(active).div_(q["den"])
    base = torch.addcmul(g_t, t, g_d2, value=-2)  # d loss / d e with s fixed
    g_e = torch.addcmul(base, a, b)
    g_b = base.mul_(s).addcmul_(a, torch.addcmul(e, b, s, value=2))
    g_f = torch.addcmul(-a, s, g_d2, value=2)
    g_c = torch.addcmul(-a, s, g_d2).mul_(s)
    return g_e, g_b, g_f, g_c, g_d2


def _logits(sd: torch.Tensor, t: torch.Tensor, k: _Constants) -> dict:
    """Coverage logits z from signed distances sd (m) and depths t (m) of the closest points.

    A closest point short of the near plane by dp counts as dp^2 / softness further away, which
    removes primitives behind the camera smoothly (C1 in t); then z is minus the distance in
    pixels at the closest point's depth, times the sharpness. Logits beyond +-_MAX_LOGIT change
    nothing (sigmoid' < 1e-17) but would take the sigmoid's slow path.
    """
    t_safe = t.clamp_min(k.near)
    dp = t_safe - t
    z = sd.addcmul(dp, dp, value=1.0 / k.softness).mul_(-k.slope).div_(t_safe).clamp_(-_MAX_LOGIT, _MAX_LOGIT)
    return dict(z=z, t=t, t_safe=t_safe, dp=dp)


def _logits_backward(g_z: torch.Tensor, q: dict, k: _Constants):
    """d loss / d sd and d loss / d t from d loss / d z: z = -kappa (sd + dp^2 / softness) / t_safe,
    so d z / d sd = -kappa / t_safe and d z / d t = -z / t_safe [t > near] + 2 kappa dp / (softness t_safe)."""
    g_zt = g_z / q["t_safe"]
    beyond = torch.gt(q["t"], k.near, out=torch.empty_like(g_zt))
    g_t = (g_zt * q["z"]).mul_(beyond).neg_().addcmul_(g_zt, q["dp"], value=2 * k.slope / k.softness)
    return g_zt.mul_(-k.slope), g_t


_CULL_FROM = 4  # images per chunk from which culling pays for its bookkeeping


def _culled(bound: torch.Tensor, depth: torch.Tensor, k: _Constants) -> torch.Tensor:
    """Where a lower bound `bound` (n, J, T) of the signed distance (m) and an upper bound
    `depth` (n, J, T or 1) of the depth (m) of every ray of a tile prove its logits clamped
    at -_MAX_LOGIT, so the primitive need not be computed there."""
    return bound >= depth.clamp_min(k.near) * (_MAX_LOGIT / k.slope)


class _Selection:
    """The (image, primitive, tile) triples of n images, J primitives and T tiles of S slots
    that are computed, as rows.

    With culling (`culled` (n, J, T) given): one row of S slots per kept triple. Without: one row
    of T * S slots per (image, primitive), so the rows are views of the dense (n, J, P') planes.
    """

    def __init__(self, n: int, j: int, tiles: _Tiles, culled: torch.Tensor | None = None):
        self.n, self.j, self.t, self.s = n, j, tiles.centre.shape[1], tiles.size
        self.index = None if culled is None else (~culled).nonzero(as_tuple=True)
        if self.index is not None:
            image, primitive, tile = self.index
            self.row = image * j + primitive  # per (image, primitive)
            self.block = self.row * self.t + tile  # in (n * J * T, S)
            self.slots = image * self.t + tile  # in (n * T, S)

    def dense(self, v: torch.Tensor) -> torch.Tensor:
        """(n, J, P') -> (rows, slots)."""
        if self.index is None:
            return v.reshape(self.n * self.j, self.t * self.s)
        return v.reshape(-1, self.s)[self.block]

    def dense3(self, v: torch.Tensor) -> torch.Tensor:
        """(n, J, 3, P') -> (rows, 3, slots)."""
        if self.index is None:
            return v.reshape(self.n * self.j, 3, self.t * self.s)
        return v.reshape(-1, 3, self.t, self.s)[self.row, :, self.index[2]]

    def per_pair(self, v: torch.Tensor) -> torch.Tensor:
        """(n * J, ...) per (image, primitive) -> (rows, ...)."""
        return v if self.index is None else v[self.row]

    def per_primitive(self, v: torch.Tensor) -> torch.Tensor:
        """(J, ...) -> (rows, ...)."""
        if self.index is None:
            return v[None].expand(self.n, *v.shape).reshape(self.n * self.j, *v.shape[1:])
        return v[self.index[1]]

    def to_dense(self, values: torch.Tensor) -> torch.Tensor:
        """(rows, slots) or (rows, 3, slots) -> (n, J, P') or (n, J, 3, P'), zero where culled."""
        if self.index is None:
            return values.view(self.n, self.j, *values.shape[1:-1], self.t * self.s)
        if values.ndim == 2:
            dense = values.new_zeros(self.n * self.j * self.t, self.s)
            dense[self.block] = values
        else:
            dense = values.new_zeros(self.n * self.j, 3, self.t, self.s)
            dense[self.row, :, self.index[2]] = values
        return dense.view(self.n, self.j, *values.shape[1:-1], self.t * self.s)

    def sum_per_pair(self, values: torch.Tensor) -> torch.Tensor:
        """(rows, ...) -> (n * J, ...) summed over each pair's rows."""
        if self.index is None:
            return values
        return values.new_zeros(self.n * self.j, *values.shape[1:]).index_add_(0, self.row, values)


def _capsule_selection(x: _Inputs, tiles: _Tiles, k: _Constants, cull: bool) -> tuple[_Selection, tuple]:
    """The capsules' rows, and their products f = u.p0, c = u.u, pp = p0.p0 (n, K, 1).

    Culling: a ray d within chord delta of the tile's centre ray passes at least sd_c - R delta
    from a capsule (sd_c: the centre ray's distance, R: the capsule's farthest point from the
    camera), and its closest point lies at a depth of at most R.
    """
    n, nk = x.p0.shape[:2]
    f = (x.u * x.p0).sum(-1, keepdim=True)
    c = (x.u * x.u).sum(-1, keepdim=True)
    pp = (x.p0 * x.p0).sum(-1, keepdim=True)
    culled = None
    if cull:
        eb = torch.cat([x.p0, x.u], dim=1) @ tiles.centre  # (n, 2K, T)
        sd_c = _segment_distance(eb[:, :nk], eb[:, nk:], f, c, pp, x.radius[:, None])["sd"]
        reach = torch.maximum(pp, (x.p0 + x.u).square().sum(-1, keepdim=True)).sqrt_()  # R, (n, K, 1)
        culled = _culled(torch.addcmul(sd_c, reach, tiles.spread, value=-1), reach, k)
    return _Selection(n, nk, tiles, culled), (f, c, pp)


def _capsule_planes(x: _Inputs, tiles: _Tiles, sel: _Selection, products: tuple, out: tuple) -> dict:
    """Signed distances and depths of the capsules on their rows, written into `out` (sd, t),
    with what the backward pass reuses."""
    f, c, pp = products
    q = _segment_distance(sel.dense(x.p0 @ tiles.d), sel.dense(x.u @ tiles.d), sel.per_pair(f.view(-1, 1)),
                          sel.per_pair(c.view(-1, 1)), sel.per_pair(pp.view(-1, 1)),
                          sel.per_primitive(x.radius[:, None]), out)
    q["sel"] = sel
    return q


def _ellipsoid_selection(x: _Inputs, tiles: _Tiles, k: _Constants, cull: bool) -> _Selection:
    """The ellipsoids' rows.

    Culling: with semi-axes a_min..a_max and the centre c at distance delta from the ray's line
    (delta >= delta_c - |c| chord, as for capsules), du >= delta / a_max; the closest point
    t d = c + R diag(axes) pc gives t <= |c| + metric, and metric >= a_min du, so
    sd / t >= a_min (du - 1) / (|c| + a_min du), which grows with du.
    """
    n, ne = x.eye.shape[:2]
    culled = None
    if cull:
        axes = x.axes2.sqrt()
        a_min, a_max = axes.amin(-1)[:, None], axes.amax(-1)[:, None]  # (E, 1)
        centre = torch.linalg.solve(x.m, x.eye[..., None]).neg_()[..., 0]  # (n, E, 3) camera frame
        cc = centre.square().sum(-1, keepdim=True)
        along = centre @ tiles.centre  # (n, E, T)
        reach = cc.sqrt()
        delta = torch.addcmul(cc, along, along, value=-1).clamp_min_(0).sqrt_()
        du = torch.addcmul(delta, reach, tiles.spread, value=-1).div_(a_max)
        culled = _culled(du.sub(1).mul_(a_min), torch.addcmul(reach, a_min, du), k)
    return _Selection(n, ne, tiles, culled)


def _ellipsoid_planes(x: _Inputs, tiles: _Tiles, sel: _Selection, out: tuple) -> dict:
    """Signed distances and depths of the ellipsoids on their rows, written into `out` (sd, t),
    with what the backward pass reuses.

    In unit space the ray is o + t D (D = M d), closest to the centre at t = -o.D / D.D, in
    pc = o + t D: unit distance du = |pc|, and metric = |diag(axes) pc| maps it back to metres
    (sums of squares, free of cancellation); sd = metric (1 - 1 / du).
    """
    dd = sel.dense3(x.m @ tiles.d)  # (rows, 3, slots)
    o = sel.per_pair(x.eye.reshape(-1, 3))[..., None]  # (rows, 3, 1)
    axes2 = sel.per_primitive(x.axes2)[..., None]
    h = (dd * dd).sum(1)
    te = torch.div((o * dd).sum(1), h, out=out[1]).neg_()
    pc = torch.addcmul(o, te[:, None], dd)
    pc2 = pc * pc
    du = pc2.sum(1).clamp_min_(_EPS_SQ).sqrt_()
    metric = (pc2 * axes2).sum(1).clamp_min_(_EPS_SQ).sqrt_()
    torch.sub(metric, metric / du, out=out[0])
    return dict(t=te, dd=dd, o=o, axes2=axes2, h=h, pc=pc, du=du, metric=metric, sel=sel)


class _Joined:
    """One (rows, slots) plane over all solids, the capsules' rows first, so that the logits, the
    sigmoid and the product over solids run once: the capsules and ellipsoids write their signed
    distances and depths into the rows of `sd` and `t` that `split` gives them."""

    def __init__(self, cap: _Selection, ell: _Selection, like: torch.Tensor):
        self.cap, self.ell = cap, ell
        self.dense = cap.index is None
        if self.dense:
            self.split_at, width = cap.n * cap.j, cap.t * cap.s
            rows = self.split_at + ell.n * ell.j
        else:
            self.slots = torch.cat([cap.slots, ell.slots])
            self.split_at, width, rows = cap.slots.shape[0], cap.s, self.slots.shape[0]
        self.sd = like.new_empty(rows, width)
        self.t = like.new_empty(rows, width)

    def split(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, slots) -> the capsules' and the ellipsoids' rows (views)."""
        return v[:self.split_at], v[self.split_at:]

    def times_slot(self, v: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """values (rows, slots) times v (n, P') per image, each row by its own slots."""
        if not self.dense:
            return v.view(-1, self.cap.s)[self.slots].mul_(values)
        out = torch.empty_like(values)
        c, e, p = self.cap, self.ell, v.shape[-1]
        a, b = self.split(out)
        va, vb = self.split(values)
        torch.mul(va.view(c.n, c.j, p), v[:, None], out=a.view(c.n, c.j, p))
        torch.mul(vb.view(e.n, e.j, p), v[:, None], out=b.view(e.n, e.j, p))
        return out

    def keep(self, coverage: torch.Tensor) -> torch.Tensor:
        """prod over solids of (1 - coverage) per slot, (n, P'), from the rows' coverages."""
        c, e = self.cap, self.ell
        if self.dense:
            a, b = self.split(torch.rsub(coverage, 1))
            p = coverage.shape[-1]
            return a.view(c.n, c.j, p).prod(1).mul_(b.view(e.n, e.j, p).prod(1))
        log_keep = coverage.new_zeros(c.n * c.t, c.s).index_add_(0, self.slots, torch.log1p(-coverage))
        return log_keep.exp_().view(c.n, c.t * c.s)


def _planes(x: _Inputs, layouts: _Layouts, k: _Constants) -> dict:
    """The logits of n images on the tiles each solid may reach, their layout `tiles`, and
    1 - coverage keep_all (n, P') per slot: 1 - coverage = prod_k (1 - sigmoid(z_k)).

    From _CULL_FROM images on, a solid is skipped on a tile where a bound proves every logit
    clamped at -_MAX_LOGIT (coverage < 1e-17), so the image is the same either way.
    """
    cull = x.p0.shape[0] >= _CULL_FROM
    tiles = layouts.tiled if cull else layouts.whole
    cap_sel, products = _capsule_selection(x, tiles, k, cull)
    joined = _Joined(cap_sel, _ellipsoid_selection(x, tiles, k, cull), x.p0)
    (sd_cap, sd_ell), (t_cap, t_ell) = joined.split(joined.sd), joined.split(joined.t)
    cap = _capsule_planes(x, tiles, cap_sel, products, (sd_cap, t_cap))
    ell = _ellipsoid_planes(x, tiles, joined.ell, (sd_ell, t_ell))
    q = _logits(joined.sd, joined.t, k)
    q["sigmoid"] = torch.sigmoid(q["z"])
    return dict(cap=cap, ell=ell, tiles=tiles, joined=joined, logits=q, keep_all=joined.keep(q["sigmoid"]))


def _image(keep_all: torch.Tensor, tiles: _Tiles, k: _Constants) -> torch.Tensor:
    """background + (arm - background) (1 - keep_all), in the image's pixel order."""
    image = keep_all if tiles.slot is None else keep_all[:, tiles.slot]
    return image.mul(k.background - k.arm).add_(k.arm)


def _capsule_backward(g_sd: torch.Tensor, g_t: torch.Tensor, x: _Inputs, tiles: _Tiles, q: dict):
    """d loss / d p0 and u (n, K, 3), from d loss / d sd and d loss / d t on the capsules' rows."""
    n, nk = x.p0.shape[:2]
    sel = q["sel"]
    g_e, g_b, g_f, g_c, g_pp = _segment_distance_backward(g_sd, g_t, q)
    # e = d.p0, b = d.u per slot; f = u.p0, c = u.u, pp = p0.p0 per capsule.
    g_ed, g_bd = (sel.to_dense(g) @ tiles.d.T for g in (g_e, g_b))  # (n, K, 3)
    g_f, g_c, g_pp = (sel.sum_per_pair(g.sum(-1)).view(n, nk, 1) for g in (g_f, g_c, g_pp))
    grad_p0 = torch.addcmul(g_ed, g_f, x.u).addcmul_(g_pp, x.p0, value=2)
    grad_u = torch.addcmul(g_bd, g_f, x.p0).addcmul_(g_c, x.u, value=2)
    return grad_p0, grad_u


def _ellipsoid_backward(g_se: torch.Tensor, g_te: torch.Tensor, x: _Inputs, tiles: _Tiles, q: dict):
    """d loss / d m (n, E, 3, 3) and eye (n, E, 3), from d loss / d sd and d loss / d t on the
    ellipsoids' rows."""
    sel = q["sel"]
    te, du, metric, pc, dd, h, o = q["t"], q["du"], q["metric"], q["pc"], q["dd"], q["h"], q["o"]
    # sd = metric (1 - 1 / du), du^2 = |pc|^2, metric^2 = |diag(axes) pc|^2; g_du2 and g_m2 are
    # twice d loss / d du^2 and d loss / d metric^2, so d loss / d pc = pc (g_du2 + g_m2 axes^2).
    g_du2 = (g_se * metric).div_(du * du * du)
    g_m2 = (g_se - g_se / du).div_(metric)
    g_pc = torch.addcmul(g_du2[:, None], g_m2[:, None], q["axes2"]).mul_(pc)  # (rows, 3, slots)
    r = (g_te + (g_pc * dd).sum(1)).div_(h)[:, None]  # d loss / d t over h
    te = te[:, None]
    g_dd = torch.addcmul(te * g_pc, r * te, dd, value=-2).sub_(r * o)
    grad_m = sel.to_dense(g_dd) @ tiles.d.T  # (n, E, 3, 3)
    grad_eye = sel.sum_per_pair((g_pc - r * dd).sum(-1)).view_as(x.eye)
    return grad_m, grad_eye


def _chunk_backward(grad_image: torch.Tensor, x: _Inputs, k: _Constants, q: dict):
    """Gradients of the loss with respect to p0, u, m and eye of n images, given their planes
    q from _planes."""
    # d image / d z_k = (arm - background) keep_all sigmoid(z_k), per slot.
    tiles = q["tiles"]
    if tiles.slot is None:
        g_slot = grad_image * q["keep_all"]
    else:
        g_slot = grad_image.new_zeros(q["keep_all"].shape)
        g_slot[:, tiles.slot] = grad_image
        g_slot.mul_(q["keep_all"])
    g_slot.mul_(k.arm - k.background)
    joined, logits = q["joined"], q["logits"]
    g_sd, g_t = _logits_backward(joined.times_slot(g_slot, logits["sigmoid"]), logits, k)
    (g_sd_cap, g_sd_ell), (g_t_cap, g_t_ell) = joined.split(g_sd), joined.split(g_t)
    return (*_capsule_backward(g_sd_cap, g_t_cap, x, tiles, q["cap"]),
            *_ellipsoid_backward(g_sd_ell, g_t_ell, x, tiles, q["ell"]))


def shade_forward(x: _Inputs, layouts: _Layouts, k: _Constants, keep: bool) -> tuple[torch.Tensor, list]:
    """Intensity (B, P) of the solids x, and (if `keep` and not k.recompute) the per-pixel
    planes of each chunk of k.chunk images for shade_backward."""
    images, planes = [], []
    b = x.p0.shape[0]
    for i in range(0, max(b, 1), k.chunk):  # an empty batch makes one empty chunk
        q = _planes(x if b <= k.chunk else x.rows(slice(i, i + k.chunk)), layouts, k)
        images.append(_image(q["keep_all"], q["tiles"], k))
        if keep and not k.recompute:
            planes.append(q)
    return (images[0] if len(images) == 1 else torch.cat(images)), planes


def shade_backward(grad_image: torch.Tensor, x: _Inputs, layouts: _Layouts, k: _Constants, planes: list):
    """Gradients (p0, u, m, eye) of the loss from d loss / d intensity (B, P), with the planes
    kept by shade_forward (or, if none were kept, recomputed chunk by chunk)."""
    parts = []
    b = x.p0.shape[0]
    for j, i in enumerate(range(0, max(b, 1), k.chunk)):
        xi = x if b <= k.chunk else x.rows(slice(i, i + k.chunk))
        q = planes[j] if planes else _planes(xi, layouts, k)
        parts.append(_chunk_backward(grad_image[i:i + k.chunk], xi, k, q))
    return parts[0] if len(parts) == 1 else [torch.cat(p) for p in zip(*parts)]


class _SoftSilhouette(torch.autograd.Function):
    """Intensity (B, P) of capsules and ellipsoids, with a hand-written backward pass.

    The batch is worked through in chunks. The per-pixel planes of each chunk are kept for
    the backward pass, or (k.recompute, or no gradient needed) dropped and recomputed there.
    Per-pixel derivatives become gradients of the primitives' parameters through a few
    matrix products.
    """

    @staticmethod
    def forward(ctx, p0, u, m, eye, radius, axes2, layouts: _Layouts, k: _Constants):
        x = _Inputs(p0, u, m, eye, radius, axes2)
        ctx.save_for_backward(*x)
        ctx.layouts, ctx.constants = layouts, k
        image, ctx.planes = shade_forward(x, layouts, k, keep=any(ctx.needs_input_grad))
        return image

    @staticmethod
    def backward(ctx, grad_image):
        grads = shade_backward(grad_image, _Inputs(*ctx.saved_tensors), ctx.layouts, ctx.constants, ctx.planes)
        ctx.planes = None
        return (*grads, None, None, None, None)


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
        self._layouts = None  # (key of the rays, their _Layouts), reused between calls

    def set_sharpness(self, sharpness: float) -> None:
        """Change the sharpness (e.g. from a SharpnessSchedule)."""
        self.settings = replace(self.settings, sharpness=float(sharpness))

    def _ray_layouts(self, rays: torch.Tensor, dtype: torch.dtype) -> _Layouts:
        if rays.ndim != 3 or rays.shape[-1] != 3:
            raise ValueError(f"Expected rays of shape (H, W, 3); got {tuple(rays.shape)}")
        key = (rays.data_ptr(), rays._version, rays.shape, rays.device, dtype, self.settings.tile_size)
        if self._layouts is None or self._layouts[0] != key:
            layouts = _Layouts(_make_tiles(rays, self.settings.tile_size, dtype),
                               _make_tiles(rays, max(rays.shape[:2]), dtype))
            self._layouts = (key, layouts)
        return self._layouts[1]

    def prepare(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, pixel_angle: float,
                near: float, background: float, arm: float) -> tuple[_Inputs, _Layouts, _Constants]:
        """Validated kernel inputs of one call (for shade_forward / shade_backward)."""
        p0, u, radius = capsules
        m, eye, axes = ellipsoids
        if p0.ndim != 3 or p0.shape[-1] != 3 or u.shape != p0.shape or radius.shape != p0.shape[1:2]:
            raise ValueError("Expected capsules with start and axis (B, K, 3) and radius (K,); got "
                             f"{tuple(p0.shape)}, {tuple(u.shape)}, {tuple(radius.shape)}")
        b, e = p0.shape[0], eye.shape[1]
        if m.shape != (b, e, 3, 3) or eye.shape != (b, e, 3) or axes.shape != (e, 3):
            raise ValueError("Expected ellipsoids with to_unit (B, E, 3, 3), eye (B, E, 3), semi_axes (E, 3); got "
                             f"{tuple(m.shape)}, {tuple(eye.shape)}, {tuple(axes.shape)}")
        s = self.settings
        k = _Constants(s.sharpness / pixel_angle, float(near), s.depth_softness, background, arm, s.batch_chunk,
                       s.recompute)
        return _Inputs(p0, u, m, eye, radius, axes.square()), self._ray_layouts(rays, p0.dtype), k

    def _shade(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, pixel_angle: float,
               near: float, background: float, arm: float) -> torch.Tensor:
        x, layouts, k = self.prepare(capsules, ellipsoids, rays, pixel_angle, near, background, arm)
        image = _SoftSilhouette.apply(*x, layouts, k)
        return image.reshape(x.p0.shape[0], *rays.shape[:2])

    def coverage(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, *,
                 pixel_angle: float, near: float) -> torch.Tensor:
        return self._shade(capsules, ellipsoids, rays, pixel_angle, near, 0.0, 1.0)

    def forward(self, capsules: Capsules, ellipsoids: Ellipsoids, rays: torch.Tensor, *,
                pixel_angle: float, near: float) -> torch.Tensor:
        s = self.settings
        return self._shade(capsules, ellipsoids, rays, pixel_angle, near, s.background, s.arm)
