"""Small forward models with answers known in closed form, shared by the engine tests (float64)."""

import math

import torch

from pixelai import ForwardModel

TWO_JOINTS = ("LShoulderPitch", "LShoulderRoll")  # |mu| < 0.3 rad stays well inside their limits


class LinearModel(ForwardModel):
    """g(mu) = A mu + b, b = 0.5, with A seeded (entries within +-0.1)."""

    def __init__(self, joints=TWO_JOINTS, image_shape=(3, 4), *, seed=0, input_scale=None):
        super().__init__()
        self.joint_names = tuple(joints)
        self.image_shape = tuple(image_shape)
        pixels = image_shape[0] * image_shape[1]
        gen = torch.Generator().manual_seed(seed)
        self.register_buffer("A", (torch.rand(pixels, len(joints), generator=gen, dtype=torch.float64) - 0.5) * 0.2)
        self.register_buffer("b", torch.full((pixels,), 0.5, dtype=torch.float64))
        if input_scale is not None:
            self.register_buffer("input_scale", torch.tensor(input_scale, dtype=torch.float64))

    def predict(self, mu):
        return (mu @ self.A.T.to(mu.dtype) + self.b.to(mu.dtype)).reshape(-1, 1, *self.image_shape)


class PoisonModel(LinearModel):
    """Linear, but NaN wherever mu_0 > 1 (log of a negative number)."""

    def predict(self, mu):
        return super().predict(mu) + 0.0 * torch.log(1.0 - mu[:, :1]).reshape(-1, 1, 1, 1)


class SmoothModel(ForwardModel):
    """A smooth nonlinear g: sigmoid(W dropout(tanh(V mu + c))), V, c, W seeded; counts its calls.

    trainable: V, c, W as parameters (else buffers); dropout: its probability in train mode.
    """

    def __init__(self, joints=TWO_JOINTS, image_shape=(4, 5), *, seed=1, hidden=8, w_scale=1.0, dropout=0.0,
                 trainable=False):
        super().__init__()
        self.joint_names = tuple(joints)
        self.image_shape = tuple(image_shape)
        gen = torch.Generator().manual_seed(seed)
        tensors = {"V": torch.randn(hidden, len(joints), generator=gen, dtype=torch.float64),
                   "c": torch.randn(hidden, generator=gen, dtype=torch.float64) * 0.1,
                   "W": torch.randn(image_shape[0] * image_shape[1], hidden, generator=gen, dtype=torch.float64)
                   * w_scale}
        for name, value in tensors.items():
            if trainable:
                setattr(self, name, torch.nn.Parameter(value))
            else:
                self.register_buffer(name, value)
        self.drop = torch.nn.Dropout(dropout)
        self.calls = 0

    def predict(self, mu):
        self.calls += 1
        hidden = self.drop(torch.tanh(mu @ self.V.T + self.c))
        return torch.sigmoid(hidden @ self.W.T).reshape(-1, 1, *self.image_shape)


class WavyModel(ForwardModel):
    """Half the pixels 0.5 + 0.3 sin(5 mu_0 + phase), the other half linear in mu_0 and mu_1, so
    the visual error has its global minimum at the truth and local ones about 2 pi / 5 rad away in
    mu_0, each a little higher (the linear pixels)."""

    def __init__(self):
        super().__init__()
        self.joint_names = TWO_JOINTS
        self.image_shape = (4, 5)
        self.register_buffer("phase", torch.linspace(0, math.pi, 10, dtype=torch.float64))
        gen = torch.Generator().manual_seed(0)
        self.register_buffer("A", (torch.rand(10, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.2)

    def predict(self, mu):
        waves = 0.5 + 0.3 * torch.sin(5 * mu[:, :1] + self.phase.to(mu.dtype))
        linear = 0.5 + mu @ self.A.T.to(mu.dtype)
        return torch.cat([waves, linear], dim=1).reshape(-1, 1, *self.image_shape)


def central_differences(f, mu, eps=1e-6):
    """(B, P, n): central differences of f(mu).flatten(1) in each joint of mu (B, n)."""
    columns = []
    for j in range(mu.shape[1]):
        step = torch.zeros_like(mu)
        step[:, j] = eps
        columns.append((f(mu + step) - f(mu - step)).flatten(1) / (2 * eps))
    return torch.stack(columns, dim=2)
