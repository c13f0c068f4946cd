"""A learned shading on the analytic silhouette: g(mu) = s(mu) + ShadingNet(s(mu), mu).

    model = load_shipped_shaded()           # or pixelai.load_forward_model("shaded")
    image = model(mu)                       # mu (B, 4) rad -> (B, 1, 56, 80) in [0, 1]

The silhouette model s places the arm where the URDF's kinematics and the camera put it, but
paints it one flat grey; the world shades it, and its meshes are not quite the silhouette's
solids. `ShadingNet`, a small convolutional network, learns that difference from the world's
views (`renderers/shading_training.py`, `pixelai train-shading`): it sees the silhouette's image,
the pixel coordinates and the joint angles, and adds a correction. Where the decoder must learn
where the arm is from 4 numbers, this model is told, so it needs far fewer weights and far less
training, and it keeps the silhouette's exact geometry in the tails of the pose distribution.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pixelai.constants import IMAGE_SHAPE, JOINT_LIMITS, JOINT_NAMES
from pixelai.conv_decoder import atomic_torch_save, load_weights_only
from pixelai.forward_model import ForwardModel
from pixelai.free_energy import jacobian_forward

from .silhouette_model import SilhouetteModel

ARCHITECTURE = "renderers.ShadingNet"
ARCHITECTURE_VERSION = 1
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "pixelai" / "checkpoints" / "shading_sim.pt"


@dataclass(frozen=True)
class ShadingConfig:
    """ShadingNet's size: `channels` per hidden layer; one 3x3 convolution per entry of
    `dilations` (its dilation) between the input and output convolutions. The default sees 41
    pixels across, half the image's width."""

    channels: int = 16
    dilations: tuple[int, ...] = (1, 2, 4, 8, 1, 2)

    def __post_init__(self):
        if isinstance(self.channels, bool) or not isinstance(self.channels, int) or self.channels < 1:
            raise ValueError(f"Expected channels an int >= 1; got {self.channels!r}")
        object.__setattr__(self, "dilations", tuple(self.dilations))
        if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in self.dilations):
            raise ValueError(f"Expected dilations ints >= 1; got {self.dilations!r}")


class ShadingNet(nn.Module):
    """The correction (B, 1, H, W) (image units) to a silhouette image base (B, 1, H, W) in [0, 1]
    at joint angles mu (B, n) rad.

    Its input channels: 4 base - 2, the pixel's x and y in [-1, 1], and each joint angle min-max
    normalised to [-1, 1] over joint_min..joint_max (rad, shape (n,)), constant over the image.
    The output convolution starts at zero, so an untrained net leaves the silhouette as it is.
    """

    def __init__(self, joint_min, joint_max, *, joint_names=JOINT_NAMES, config: ShadingConfig | None = None,
                 image_shape: tuple[int, int] = IMAGE_SHAPE):
        super().__init__()
        config = config or ShadingConfig()
        jmin = torch.as_tensor(np.asarray(joint_min, dtype=np.float64), dtype=torch.float32)
        jmax = torch.as_tensor(np.asarray(joint_max, dtype=np.float64), dtype=torch.float32)
        n = len(joint_names)
        if jmin.shape != (n,) or jmax.shape != (n,) or not (jmax > jmin).all():
            raise ValueError(f"Expected joint ranges of shape ({n},) with max > min; got min {jmin.tolist()}, "
                             f"max {jmax.tolist()}")
        self.config, self.joint_names, self.image_shape = config, tuple(joint_names), tuple(image_shape)
        self.register_buffer("joint_min", jmin)
        self.register_buffer("input_scale", 2.0 / (jmax - jmin))
        h, w = self.image_shape
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("coords", torch.stack([xx, yy])[None])
        c = config.channels
        convs = [nn.Conv2d(3 + n, c, 3, padding=1)]
        convs += [nn.Conv2d(c, c, 3, padding=d, dilation=d) for d in config.dilations]
        convs.append(nn.Conv2d(c, 1, 3, padding=1))
        nn.init.zeros_(convs[-1].weight)
        nn.init.zeros_(convs[-1].bias)
        self.convs = nn.ModuleList(convs)

    @property
    def joint_max(self) -> torch.Tensor:
        return self.joint_min + 2.0 / self.input_scale

    def _inputs(self, base: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        b = base.shape[0]
        angles = (mu.to(base.dtype) - self.joint_min) * self.input_scale - 1.0
        # channels-last: the CPU's convolutions of so few channels run about twice as fast in it
        return torch.cat([4.0 * base - 2.0, self.coords.expand(b, -1, -1, -1),
                          angles[:, :, None, None].expand(-1, -1, *self.image_shape)],
                         dim=1).contiguous(memory_format=torch.channels_last)

    def forward(self, base: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        h = self._inputs(base.to(self.coords.dtype), mu)
        for i, conv in enumerate(self.convs):
            h = conv(h)
            if i < len(self.convs) - 1:
                h = torch.relu(h)
        return h

    @torch.no_grad()
    def tangents(self, base: torch.Tensor, mu: torch.Tensor, d_base: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(correction (B, 1, H, W), its derivatives (B, n, 1, H, W) along each joint) given d_base
        (B, n, 1, H, W), the silhouette's derivatives: forward-mode differentiation carried through
        the layers beside the activations (convolutions without bias, ReLU by its mask)."""
        b, n = mu.shape
        h = self._inputs(base, mu)
        t = h.new_zeros(b, n, *h.shape[1:])
        t[:, :, :1] = 4.0 * d_base
        t[:, :, 3:] = torch.diag_embed(self.input_scale.expand(b, n))[..., None, None]
        t = t.flatten(0, 1).contiguous(memory_format=torch.channels_last)
        for i, conv in enumerate(self.convs):
            h = conv(h)
            t = nn.functional.conv2d(t, conv.weight, None, conv.stride, conv.padding, conv.dilation)
            if i < len(self.convs) - 1:
                keep = h > 0
                h.mul_(keep)
                t.view(b, n, *t.shape[1:]).mul_(keep[:, None])
        return h, t.view(b, n, *t.shape[1:])


class ShadedSilhouetteModel(ForwardModel):
    """g(mu) = clamp(s(mu) + shading(s(mu), mu), 0, 1), s a SilhouetteModel (module docstring).

    shading: a trained ShadingNet over the silhouette's joints; silhouette: the SilhouetteModel it
    was trained on (default: the project's, with its calibrated shader). forward(mu): (B, n) rad ->
    (B, 1, 56, 80) in [0, 1]; jacobian(mu) gives g and the exact dg/dmu for the Newton updates.
    """

    def __init__(self, shading: ShadingNet, *, silhouette: SilhouetteModel | None = None):
        super().__init__()
        silhouette = silhouette or SilhouetteModel()
        if tuple(shading.joint_names) != tuple(silhouette.joint_names) or \
                tuple(shading.image_shape) != tuple(silhouette.image_shape):
            raise ValueError(f"Expected a ShadingNet over the silhouette's joints {silhouette.joint_names} and image "
                             f"{silhouette.image_shape}; got {shading.joint_names} and {shading.image_shape}")
        self.silhouette, self.shading = silhouette, shading
        self.joint_names, self.image_shape = silhouette.joint_names, silhouette.image_shape
        self.metadata: dict = {}

    def predict(self, mu: torch.Tensor) -> torch.Tensor:
        """mu (B, n) rad -> clamp(silhouette + shading, 0, 1), (B, 1, 56, 80)."""
        base = self.silhouette(mu)
        return (base + self.shading(base, mu).to(base.dtype)).clamp(0.0, 1.0)

    def jacobian(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g(mu) (B, P) and dg/dmu (B, P, n), P = 56 * 80: the silhouette's Jacobian
        (free_energy.jacobian_forward) carried through the net (ShadingNet.tangents)."""
        mu = self.check_mu(mu)
        b, n = mu.shape
        g_base, j_base = jacobian_forward(self.silhouette, mu)
        base = g_base.view(b, 1, *self.image_shape)
        d_base = j_base.transpose(1, 2).reshape(b, n, 1, *self.image_shape)
        dtype = self.shading.joint_min.dtype
        r, d_r = self.shading.tangents(base.to(dtype), mu, d_base.to(dtype))
        raw = base + r.to(mu.dtype)
        inside = ((raw > 0) & (raw < 1)).to(mu.dtype)
        jac = (d_base + d_r.to(mu.dtype)) * inside[:, None]
        return raw.clamp(0.0, 1.0).flatten(1), jac.flatten(2).transpose(1, 2)

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self, path, **metadata) -> Path:
        """Write the ShadingNet (state_dict + metadata, with the silhouette's shader settings it
        was trained on) atomically; extra keyword metadata is stored."""
        path = Path(path)
        net = self.shading
        meta = {**self.metadata, **metadata}
        meta.update(architecture=ARCHITECTURE, version=ARCHITECTURE_VERSION, joint_names=list(net.joint_names),
                    joint_min=net.joint_min.tolist(), joint_max=net.joint_max.tolist(),
                    image_shape=list(net.image_shape), config=asdict(net.config),
                    shader=shader_look(self.silhouette))
        state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
        atomic_torch_save({"metadata": meta, "state_dict": state}, path)
        return path

    @classmethod
    def from_checkpoint(cls, path, *, silhouette: SilhouetteModel | None = None,
                        map_location="cpu") -> "ShadedSilhouetteModel":
        """Load a checkpoint written by `save` (weights_only). The silhouette (default: the
        project's) must have the shader settings the net was trained with."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"Expected a ShadingNet checkpoint at {path}; got no file")
        blob = load_weights_only(path, map_location, "a PixelAI ShadingNet checkpoint (ShadedSilhouetteModel.save)")
        meta = blob.get("metadata", {}) if isinstance(blob, dict) else {}
        if not isinstance(meta, dict):
            raise ValueError(f"Expected the metadata of {path} a dict; got {type(meta).__name__}")
        if meta.get("architecture") != ARCHITECTURE or meta.get("version") != ARCHITECTURE_VERSION:
            raise ValueError(f"Expected architecture {ARCHITECTURE} version {ARCHITECTURE_VERSION} in {path}; got "
                             f"{meta.get('architecture')} version {meta.get('version')} (a checkpoint of another "
                             "model: the decoder's load with pixelai.ConvDecoder.from_checkpoint)")
        missing = [key for key in ("config", "joint_min", "joint_max", "joint_names", "image_shape") if key not in meta]
        if missing or "state_dict" not in blob:
            raise ValueError(f"Expected config, joint ranges, joint_names, image_shape and a state_dict in {path}; got "
                             f"none for {missing + ([] if 'state_dict' in blob else ['state_dict'])}")
        config = meta["config"]
        net = ShadingNet(meta["joint_min"], meta["joint_max"], joint_names=tuple(meta["joint_names"]),
                         config=ShadingConfig(channels=int(config["channels"]), dilations=tuple(config["dilations"])),
                         image_shape=tuple(meta["image_shape"]))
        own = net.state_dict()
        state = blob["state_dict"]
        wrong = {k: (tuple(own[k].shape), tuple(v.shape)) for k, v in state.items() if k in own and own[k].shape != v.shape}
        if wrong or set(state) != set(own):
            raise ValueError(f"Expected the ShadingNet's parameters in {path}; got shapes {wrong}, missing "
                             f"{sorted(set(own) - set(state))}, unexpected {sorted(set(state) - set(own))}")
        net.load_state_dict(state)
        silhouette = silhouette or SilhouetteModel()
        trained_on, given = meta.get("shader"), shader_look(silhouette)
        if trained_on != given:
            raise ValueError(f"Expected a silhouette with the shader settings the net was trained on, {trained_on}; "
                             f"got {given}")
        model = cls(net.eval(), silhouette=silhouette)
        model.metadata = dict(meta)
        return model.eval()


LOOK = ("sharpness", "background", "arm", "depth_softness")
"""The shader settings that change the silhouette's image (the rest are how it is computed)."""


def shader_look(silhouette: SilhouetteModel) -> dict:
    """The silhouette's shader settings in LOOK, which a ShadingNet is trained on."""
    settings = asdict(silhouette.shader.settings)
    return {k: settings[k] for k in LOOK}


def load_shipped_shaded(*, path=None, device=None) -> ShadedSilhouetteModel:
    """The shaded silhouette trained on the project's simulated NAO (pixelai/checkpoints/), or the
    checkpoint at `path` (from `pixelai train-shading`)."""
    model = ShadedSilhouetteModel.from_checkpoint(SHIPPED_CHECKPOINT if path is None else path)
    return model.to(device) if device is not None else model


def default_joint_range(joint_names=JOINT_NAMES) -> tuple[list[float], list[float]]:
    """(min, max) rad of each joint: the normalisation of a fresh ShadingNet (the joint limits)."""
    unknown = [n for n in joint_names if n not in JOINT_LIMITS]
    if unknown:
        raise ValueError(f"Expected joints among {sorted(JOINT_LIMITS)}; got {unknown}")
    return [JOINT_LIMITS[n][0] for n in joint_names], [JOINT_LIMITS[n][1] for n in joint_names]
