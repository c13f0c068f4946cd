"""The ForwardModel interface: g(mu), joint angles (rad) -> expected camera image."""

from __future__ import annotations

import torch

from .constants import IMAGE_SHAPE, JOINT_NAMES


class ForwardModel(torch.nn.Module):
    """Base class of every forward model g(mu).

    Subclasses implement `predict(mu)`; `forward(mu)` validates mu and calls it.

    mu: (B, n) joint angles in radians, float32 or float64, on the model's device, columns in
        the order of `joint_names`.
    returns: (B, 1, 56, 80) expected image in [0, 1], differentiable in mu.
    """

    joint_names: tuple[str, ...] = JOINT_NAMES
    image_shape: tuple[int, int] = IMAGE_SHAPE

    def check_mu(self, mu) -> torch.Tensor:
        """Return mu if it is a finite float32/float64 tensor (B, n) rad in joint_names order;
        else ValueError saying what was expected."""
        if not isinstance(mu, torch.Tensor):
            raise ValueError(f"Expected mu as a torch.Tensor (B, {len(self.joint_names)}); got {type(mu).__name__}")
        n = len(self.joint_names)
        if mu.ndim != 2 or mu.shape[1] != n:
            raise ValueError(
                f"Expected mu of shape (B, {n}) for joints {self.joint_names}; got shape {tuple(mu.shape)}"
            )
        if mu.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"Expected mu of dtype float32 or float64; got {mu.dtype}")
        if not torch.isfinite(mu).all():
            bad = (~torch.isfinite(mu)).any(dim=1).nonzero().flatten().tolist()
            raise ValueError(f"Expected finite mu; got NaN or inf in rows {bad}")
        return mu

    def forward(self, mu: torch.Tensor) -> torch.Tensor:
        """mu (B, n) rad in joint_names order, validated -> the expected image (B, C, H, W) in [0, 1]
        (C, H, W = 1, 56, 80 for the built-ins), differentiable in mu."""
        return self.predict(self.check_mu(mu))

    def predict(self, mu: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        """What a subclass implements: a validated mu (B, n) rad -> (B, C, H, W) in [0, 1]."""
        raise NotImplementedError(f"{type(self).__name__} must implement predict(mu)")

    @property
    def device(self) -> torch.device:
        """The device of the model's first parameter or buffer (cpu if it has none)."""
        for t in list(self.parameters()) + list(self.buffers()):
            return t.device
        return torch.device("cpu")
