"""The paper's convolutional decoder g(mu) (released architecture), with its checkpoints."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .atomic_io import atomic_path
from .constants import IMAGE_SHAPE, JOINT_NAMES
from .forward_model import ForwardModel
from .number_checks import is_int, is_real, nonnegative

ARCHITECTURE = "pixelai.ConvDecoder"
ARCHITECTURE_VERSION = 1
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "decoder_sim.pt"
# The shipped checkpoints by width: 1 is the released architecture (stage 6), 2 the same trained
# wider (stage w7: the fingers' fine-tuning below, trained on at a lower learning rate).
SHIPPED_CHECKPOINTS = {1: SHIPPED_CHECKPOINT, 2: SHIPPED_CHECKPOINT.with_name("decoder_sim_w2.pt")}
# Stage w5 of the wider decoder (shipped as width 2 until stage w6): the fusion's decoder and the
# ensemble's third member (docs/decoder_training.md).
STAGE_W5_CHECKPOINT = SHIPPED_CHECKPOINT.with_name("decoder_sim_w2_stage_w5.pt")
# Stage w6 (shipped as width 2 until stage w7): the ensemble's second member.
STAGE_W6_CHECKPOINT = SHIPPED_CHECKPOINT.with_name("decoder_sim_w2_stage_w6.pt")
# Stage w6 fine-tuned longer on more views of the hand's fingers: better at level 2, not at level 1,
# so it ships as the ensemble's first member, not as width 2 (docs/decoder_training.md).
FINGERS_CHECKPOINT = SHIPPED_CHECKPOINT.with_name("decoder_sim_w2_fingers.pt")
MAX_FOURIER_BANDS = 12  # 2^11 pi: periods far below a degree over any joint's range

# Keys of the authors' released state_dict, in the order of this module's layers.
_REFERENCE_KEYS = ("ff_layers.0", "ff_layers.2", "conv_layers.0", "conv_layers.2", "conv_layers.4",
                   "conv_layers.6", "conv_layers.9")


class ConvDecoder(ForwardModel):
    """Linear 4->512, Linear 512->1120 -> 16x7x10 -> UpConv/Conv x2 -> Dropout -> UpConv -> sigmoid.

    width: every hidden layer's size times this (1: the released network; 2: 1024 units and
    32 / 128 / 128 / 32 / 32 channels, about 4x the convolutions' cost, for a decoder whose fit
    the released size limits).
    joint_min, joint_max: per-joint range (rad), shape (n,); the input is min-max normalised to
    [-1, 1] inside the module, so gradients are with respect to radians.
    `input_scale` (n,) = 2 / (max - min) is d(normalised input)/d(radians).
    fourier_bands: K > 0 (an extension; 0 is the released network) adds to the first linear
    layer's output a bias-free linear map (`fourier`) of sin(2^k pi x) and cos(2^k pi x), k < K, of
    each normalised joint x (Fourier features: a ReLU network fits functions that change fast with
    its few inputs, such as an edge crossing a pixel, more easily from them);
    `with_fourier_bands` adds them to a trained decoder.
    forward(mu): (B, n) rad -> (B, 1, 56, 80) in [0, 1].
    """

    def __init__(self, joint_min, joint_max, *, joint_names=JOINT_NAMES, dropout: float = 0.15, width: int = 1,
                 fourier_bands: int = 0):
        super().__init__()
        jmin = torch.as_tensor(np.asarray(joint_min, dtype=np.float64), dtype=torch.float32)
        jmax = torch.as_tensor(np.asarray(joint_max, dtype=np.float64), dtype=torch.float32)
        n = len(joint_names)
        if jmin.shape != (n,) or jmax.shape != (n,):
            raise ValueError(f"Expected joint_min and joint_max of shape ({n},); got {tuple(jmin.shape)}, {tuple(jmax.shape)}")
        if not (torch.isfinite(jmin).all() and torch.isfinite(jmax).all() and (jmax > jmin).all()):
            raise ValueError(f"Expected finite joint ranges with max > min; got min {jmin.tolist()}, max {jmax.tolist()}")
        if not (is_real(dropout) and 0.0 <= dropout < 1.0):
            raise ValueError(f"Expected dropout in [0, 1); got {dropout!r}")
        if not is_int(width) or width < 1:
            raise ValueError(f"Expected width an int >= 1; got {width!r}")
        if (not is_int(fourier_bands)
                or not 0 <= fourier_bands <= MAX_FOURIER_BANDS):
            raise ValueError(f"Expected fourier_bands an int in [0, {MAX_FOURIER_BANDS}]; got {fourier_bands!r}")
        self.width = width = int(width)
        self.fourier_bands = fourier_bands = int(fourier_bands)
        self.grid = (16 * width, 7, 10)  # the feature map the linear layers reshape to
        c, wide = 16 * width, 64 * width
        self.joint_names = tuple(joint_names)
        self.register_buffer("joint_min", jmin)
        self.register_buffer("joint_max", jmax)
        self.register_buffer("input_scale", 2.0 / (jmax - jmin))
        self.ff_layers = nn.Sequential(nn.Linear(n, 512 * width), nn.ReLU(), nn.Linear(512 * width, c * 70), nn.ReLU())
        self.fourier = nn.Linear(2 * fourier_bands * n, 512 * width, bias=False) if fourier_bands else None
        self.conv_layers = nn.Sequential(
            nn.ConvTranspose2d(c, wide, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(wide, wide, 3, stride=1, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(wide, c, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=1, padding=1), nn.ReLU(),
            nn.Dropout(dropout),
            nn.ConvTranspose2d(c, 1, 4, stride=2, padding=1), nn.Sigmoid(),
        )
        self.metadata: dict = {}

    def normalize(self, mu: torch.Tensor) -> torch.Tensor:
        """Radians (B, n) -> the network's input in [-1, 1] over the training range."""
        return self._normalized(self.check_mu(mu))

    def _normalized(self, mu: torch.Tensor) -> torch.Tensor:  # mu already checked (predict, jacobian)
        return (mu - self.joint_min.to(mu.dtype)) * self.input_scale.to(mu.dtype) - 1.0

    def fourier_features(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised joints (B, n) -> (B, 2 K n): [sin(pi x), cos(pi x), sin(2 pi x), cos(2 pi x), ...],
        each block (B, n)."""
        blocks = []
        for k in range(self.fourier_bands):
            blocks += [torch.sin(2.0 ** k * math.pi * x), torch.cos(2.0 ** k * math.pi * x)]
        return torch.cat(blocks, dim=1)

    def _fourier_tangents(self, x: torch.Tensor) -> torch.Tensor:
        """d fourier_features / d mu (B, n, 2 K n): row j is the derivative along joint j (radians)."""
        scale = self.input_scale.to(x.dtype).expand_as(x)
        blocks = []
        for k in range(self.fourier_bands):
            freq = 2.0 ** k * math.pi
            blocks += [freq * torch.cos(freq * x) * scale, -freq * torch.sin(freq * x) * scale]
        return torch.cat([torch.diag_embed(block) for block in blocks], dim=2)

    def _first_layer(self, x: torch.Tensor) -> torch.Tensor:
        h = self.ff_layers[0](x)
        return h if self.fourier is None else h + self.fourier(self.fourier_features(x))

    def with_fourier_bands(self, bands: int) -> "ConvDecoder":
        """A copy with `bands` Fourier bands whose weights are zero: the same function, which
        training can then refine. Only from a decoder without them."""
        if self.fourier_bands:
            raise ValueError(f"Expected a decoder without Fourier bands; got one with {self.fourier_bands}")
        out = ConvDecoder(self.joint_min.cpu().numpy(), self.joint_max.cpu().numpy(), joint_names=self.joint_names,
                          dropout=self.conv_layers[8].p, width=self.width, fourier_bands=bands).to(self.joint_min.dtype)
        out.load_state_dict({k: v.detach().cpu() for k, v in self.state_dict().items()}, strict=False)
        if bands:
            nn.init.zeros_(out.fourier.weight)
        out.metadata = dict(self.metadata)
        return out.to(self.joint_min.device).train(self.training)

    def predict(self, mu: torch.Tensor) -> torch.Tensor:
        """mu (B, n) rad -> the expected image (B, 1, 56, 80) in [0, 1], in the network's dtype."""
        x = self._normalized(mu).to(self.joint_min.dtype)
        h = self.ff_layers[1:](self._first_layer(x)).view(-1, *self.grid)
        return self.conv_layers(h).to(mu.dtype)

    def jacobian(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g(mu) (B, P) and the exact dg/dmu (B, P, n) (P = 56 * 80), for the Newton updates.

        One pass that carries the n tangents d h / d mu_j beside the activations h through every
        layer (forward-mode differentiation written out: the linear layers without their bias,
        ReLU and sigmoid by their derivative at h), 2.5-3.5x as fast as torch's forward AD on
        this network. The feature maps are channels-last and the one-channel output layer runs as
        its sub-pixel convolution (`_subpixel_transpose`), which CPU convolutions do faster here
        (`benchmarks/jacobian_speed.py`); the values equal the module's up to float rounding.
        Eval mode only (dropout is the identity there).
        """
        if self.training:
            raise ValueError("Expected the decoder in eval mode for jacobian(); got training mode (call .eval())")
        mu = self.check_mu(mu)
        b, n = mu.shape
        with torch.no_grad():
            x = self._normalized(mu).to(self.joint_min.dtype)
            t = torch.diag_embed(self.input_scale.expand(b, n)).reshape(b * n, n)  # rows: (trial, joint)
            h, t = self._first_layer(x), nn.functional.linear(t, self.ff_layers[0].weight)
            if self.fourier is not None:
                t = t + nn.functional.linear(self._fourier_tangents(x).reshape(b * n, -1), self.fourier.weight)

            def chain(factor):  # d h' = factor * d h, factor (B, ...) shared by a trial's n tangents
                return (t.view(b, n, *factor.shape[1:]) * factor[:, None]).view_as(t)

            for layer in (*self.ff_layers[1:], None, *self.conv_layers):
                if layer is None:
                    h, t = (v.view(-1, *self.grid).contiguous(memory_format=torch.channels_last) for v in (h, t))
                elif isinstance(layer, nn.Linear):
                    h, t = layer(h), nn.functional.linear(t, layer.weight)
                elif (isinstance(layer, nn.ConvTranspose2d) and layer.out_channels == 1
                      and layer.kernel_size == (4, 4) and layer.stride == (2, 2) and layer.padding == (1, 1)):
                    kernel = _subpixel_kernel(layer.weight)
                    h = _subpixel_transpose(h, kernel, layer.bias)
                    t = _subpixel_transpose(t, kernel, None)
                elif isinstance(layer, nn.ConvTranspose2d):
                    h = layer(h)
                    t = nn.functional.conv_transpose2d(t, layer.weight, None, layer.stride, layer.padding,
                                                       layer.output_padding, layer.groups, layer.dilation)
                elif isinstance(layer, nn.Conv2d):
                    h, t = layer(h), nn.functional.conv2d(t, layer.weight, None, layer.stride, layer.padding,
                                                          layer.dilation, layer.groups)
                elif isinstance(layer, nn.ReLU):
                    t = chain(h > 0)
                    h = layer(h)
                elif isinstance(layer, nn.Sigmoid):
                    h = layer(h)
                    t = chain(h * (1 - h))
                elif not isinstance(layer, nn.Dropout):
                    raise TypeError(f"Expected the decoder's layer types; got {type(layer).__name__}")
        return h.flatten(1).to(mu.dtype), t.reshape(b, n, -1).transpose(1, 2).to(mu.dtype)

    def widened(self, factor: int, *, noise: float = 0.0, seed: int = 0) -> "ConvDecoder":
        """A ConvDecoder of width `width * factor` that computes the same function (Net2WiderNet):
        every hidden unit and channel is copied `factor` times, its incoming weights and bias
        copied, its outgoing weights divided by `factor` (ReLU commutes with the copy). `noise`
        adds N(0, (noise * std of the tensor)^2) to the copies' incoming weights (seeded), so
        that training can tell the copies apart: with noise 0 they receive the same gradients
        forever. Joint normalisation, dropout and metadata are kept.
        """
        if not is_int(factor) or factor < 1:
            raise ValueError(f"Expected factor an int >= 1; got {factor!r}")
        noise = nonnegative(noise, "noise", "a fraction of each tensor's std")
        wide = ConvDecoder(self.joint_min.cpu().numpy(), self.joint_max.cpu().numpy(), joint_names=self.joint_names,
                           dropout=self.conv_layers[8].p, width=self.width * factor,
                           fourier_bands=self.fourier_bands).to(self.joint_min.dtype)
        gen = torch.Generator().manual_seed(seed)

        def copies(t, dim):  # unit i becomes units i * factor ... i * factor + factor - 1
            return t.repeat_interleave(factor, dim=dim)

        def jitter(t):
            return t + noise * t.std() * torch.randn(t.shape, generator=gen, dtype=t.dtype) if noise else t

        old = [m for m in (*self.ff_layers, *self.conv_layers) if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d))]
        new = [m for m in (*wide.ff_layers, *wide.conv_layers) if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d))]
        cells = self.grid[1] * self.grid[2]  # the second linear layer's outputs are (channel, cell)
        with torch.no_grad():
            for i, (a, b) in enumerate(zip(old, new)):
                w, bias = a.weight.detach().cpu(), a.bias.detach().cpu()
                out_dim, in_dim = (1, 0) if isinstance(a, nn.ConvTranspose2d) else (0, 1)
                if i > 0:  # inputs: the previous layer's copies share its outgoing weight
                    w = copies(w, in_dim) / factor
                if i < len(old) - 1:  # outputs: copies of each unit (the image channel stays one)
                    if i == 1:  # Linear -> (channel, 7, 10): copy whole channels
                        w = copies(w.reshape(-1, cells, w.shape[1]), 0).reshape(-1, w.shape[1])
                        bias = copies(bias.reshape(-1, cells), 0).reshape(-1)
                    else:
                        w, bias = copies(w, out_dim), copies(bias, 0)
                    w = jitter(w)
                b.weight.copy_(w)
                b.bias.copy_(bias)
            if self.fourier is not None:  # more incoming weights of the first layer's units
                wide.fourier.weight.copy_(jitter(copies(self.fourier.weight.detach().cpu(), 0)))
        wide.metadata = dict(self.metadata)
        return wide.to(self.joint_min.device).train(self.training)

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self, path, **metadata) -> Path:
        """Write a checkpoint (state_dict + metadata) atomically; extra keyword metadata is stored."""
        path = Path(path)
        meta = {**self.metadata, **metadata}
        meta.update(architecture=ARCHITECTURE, version=ARCHITECTURE_VERSION, joint_names=list(self.joint_names),
                    joint_min=self.joint_min.tolist(), joint_max=self.joint_max.tolist(),
                    image_shape=list(IMAGE_SHAPE), dropout=float(self.conv_layers[8].p), width=self.width,
                    fourier_bands=self.fourier_bands)
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        atomic_torch_save({"metadata": meta, "state_dict": state}, path)
        return path

    @classmethod
    def from_checkpoint(cls, path, *, map_location="cpu") -> "ConvDecoder":
        """Load a checkpoint written by `save` (weights_only); clear errors for foreign files."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"Expected a ConvDecoder checkpoint at {path}; got no file")
        blob = load_weights_only(path, map_location, "a PixelAI ConvDecoder checkpoint (ConvDecoder.save)")
        if not (isinstance(blob, dict) and "metadata" in blob and "state_dict" in blob):
            raise ValueError(f"Expected a PixelAI checkpoint with 'metadata' and 'state_dict' in {path}; got "
                             f"{sorted(blob)[:6] if isinstance(blob, dict) else type(blob).__name__} "
                             "(for the authors' weights use ConvDecoder.from_reference)")
        meta = blob["metadata"]
        if not isinstance(meta, dict):
            raise ValueError(f"Expected the metadata of {path} a dict; got {type(meta).__name__}")
        if meta.get("architecture") != ARCHITECTURE or meta.get("version") != ARCHITECTURE_VERSION:
            raise ValueError(f"Expected architecture {ARCHITECTURE} version {ARCHITECTURE_VERSION} in {path}; got "
                             f"{meta.get('architecture')} version {meta.get('version')}")
        if tuple(meta.get("image_shape", ())) != IMAGE_SHAPE:
            raise ValueError(f"Expected image shape {IMAGE_SHAPE} in {path}; got {meta.get('image_shape')}")
        missing = [key for key in ("joint_min", "joint_max", "joint_names") if key not in meta]
        if missing:
            raise ValueError(f"Expected joint_min, joint_max and joint_names in the metadata of {path}; got "
                             f"none for {missing}")
        model = cls(meta["joint_min"], meta["joint_max"], joint_names=tuple(meta["joint_names"]),
                    dropout=meta.get("dropout", 0.15), width=int(meta.get("width", 1)),
                    fourier_bands=int(meta.get("fourier_bands", 0)))
        _load_state(model, blob["state_dict"], str(path))
        model.metadata = dict(meta)
        return model.eval()

    @classmethod
    def from_reference(cls, weights_path, data_range_path, *, map_location="cpu") -> "ConvDecoder":
        """Load weights saved by the authors' training code and their 2x4 data-range CSV.

        weights_path: their state_dict (keys ff_layers.0/2.*, conv_layers.0/2/4/6/9.*).
        data_range_path: CSV, first row per-joint max, second row per-joint min (rad).
        """
        rng = np.loadtxt(data_range_path, delimiter=",", ndmin=2)
        if rng.shape != (2, len(JOINT_NAMES)):
            raise ValueError(f"Expected a 2x{len(JOINT_NAMES)} data range (row 0 max, row 1 min) in "
                             f"{data_range_path}; got shape {rng.shape}")
        state = load_weights_only(weights_path, map_location, "the authors' decoder state_dict")
        if not isinstance(state, dict):
            raise ValueError(f"Expected a state_dict in {weights_path}; got {type(state).__name__}")
        expected = {f"{k}.{p}" for k in _REFERENCE_KEYS for p in ("weight", "bias")}
        if set(state) != expected:
            raise ValueError(f"Expected the released decoder's keys {sorted(expected)} in {weights_path}; got "
                             f"missing {sorted(expected - set(state))}, unexpected {sorted(set(state) - expected)}")
        model = cls(rng[1], rng[0])
        _load_state(model, state, str(weights_path), strict_buffers=False)
        model.metadata = {"source": "reference", "weights": str(weights_path)}
        return model.eval()


def load_weights_only(path, map_location, expected: str):
    """torch.load(weights_only=True), with a file that is no torch checkpoint (or holds pickled code)
    refused as not `expected`."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, KeyError, ValueError) as exc:
        raise ValueError(f"Expected {expected} in {path}; got a file that torch.load(weights_only=True) "
                         f"refuses ({type(exc).__name__}: not a torch checkpoint, or one holding more than "
                         "tensors and plain data)") from exc


def _subpixel_kernel(weight: torch.Tensor) -> torch.Tensor:
    """A ConvTranspose2d(k=4, stride=2, padding=1) weight (C_in, C_out, 4, 4) -> the equivalent
    convolution's (4 C_out, C_in, 3, 3): output pixel (2i + a, 2j + b) of channel o is channel
    4 o + 2 a + b at (i, j), which sees input rows i - 1 .. i + 1 through taps 3 - 2u + a (u = 0, 1, 2)."""
    c_in, c_out = weight.shape[:2]
    kernel = weight.new_zeros(c_out, 2, 2, c_in, 3, 3)
    for a in range(2):
        for u in range(a, a + 2):
            for b in range(2):
                for v in range(b, b + 2):
                    kernel[:, a, b, :, u, v] = weight[:, :, 3 - 2 * u + a, 3 - 2 * v + b].T
    return kernel.reshape(4 * c_out, c_in, 3, 3)


def _subpixel_transpose(x: torch.Tensor, kernel: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """ConvTranspose2d(k=4, stride=2, padding=1) of x (B, C_in, H, W) -> (B, C_out, 2H, 2W) as a 3x3
    convolution to 4 C_out channels and a pixel shuffle."""
    out = nn.functional.pixel_shuffle(nn.functional.conv2d(x, kernel, padding=1).contiguous(), 2)  # faster on NCHW
    return out if bias is None else out + bias.view(1, -1, 1, 1)


def _load_state(model: ConvDecoder, state: dict, where: str, *, strict_buffers: bool = True) -> None:
    own = model.state_dict()
    for key, value in state.items():
        if key in own and own[key].shape != value.shape:
            raise ValueError(f"Expected {key} of shape {tuple(own[key].shape)} in {where}; got {tuple(value.shape)} "
                             "(a checkpoint of another architecture)")
    missing, unexpected = model.load_state_dict(state, strict=False)
    buffers = {"joint_min", "joint_max", "input_scale"}
    missing = [k for k in missing if strict_buffers or k not in buffers]
    if missing or unexpected:
        raise ValueError(f"Expected the ConvDecoder's parameters in {where}; got missing {missing}, "
                         f"unexpected {unexpected}")


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save through atomic_path: never a half-written checkpoint."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_shipped_decoder(*, path=None, width=None, device=None) -> ConvDecoder:
    """The decoder trained on the project's simulated NAO, shipped in pixelai/checkpoints/.

    width: 1 (default) the released architecture; 2 the wider one (more accurate, about 3x the
    cost of a Jacobian). An int or its string ("2", as from the command line). path: another
    checkpoint instead (its own width); not together with width.
    """
    if width is not None and path is not None:
        raise ValueError(f"Expected either path or width; got path={path!r} and width={width!r}")
    if path is None:
        by_name = {str(w): p for w, p in SHIPPED_CHECKPOINTS.items()}
        key = "1" if width is None else str(width).strip()
        if isinstance(width, bool) or key not in by_name:
            raise ValueError(f"Expected width among {sorted(SHIPPED_CHECKPOINTS)}; got {width!r}")
        path = by_name[key]
    model = ConvDecoder.from_checkpoint(path)
    return model.to(device) if device is not None else model
