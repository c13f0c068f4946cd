"""An ensemble of forward models: one g(mu), the weighted mean of the members' predicted images.

    g(mu) = sum_k w_k g_k(mu) / sum_k w_k

Unlike the fusion (pixelai.fused_model, a sum of the members' free energies), the ensemble is a
single model of the image, so the engine, the benchmark and the plots treat it like any other.
Decoders trained apart err differently at a view; their mean errs less where it matters to
perception (docs/decoder_training.md, "An ensemble of decoders"). The registry's "ensemble"
defaults to three shipped wider decoders (the fingers' fine-tuning, stages w6 and w5) with the
variance weight below.

Where the members disagree, the mean is least to be trusted. With `variance_weight` lambda
(an extension) the ensemble also gives the members' weighted variance about their mean,

    V(mu) = sum_k w_k (g_k(mu) - g(mu))^2 / sum_k w_k        (B, P), intensity^2,

and perception (pixelai.perceive, method "newton") weighs each pixel of its error by the precision
1 / (1 + lambda V) at the current belief: the likelihood x ~ N(g(mu), Sigma_v (1 + lambda V)), in
which a pixel the members draw differently pulls the belief less (docs/engine.md, "The ensemble's
variance").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .conv_decoder import FINGERS_CHECKPOINT, STAGE_W5_CHECKPOINT, STAGE_W6_CHECKPOINT
from .forward_model import ForwardModel
from .free_energy import jacobian_forward
from .model_members import check_members, load_members, member_floats, member_names, split_member_options

DEFAULT_MEMBERS = ("decoder", "decoder", "decoder")


DEFAULT_MEMBER_OPTIONS = ({"path": str(FINGERS_CHECKPOINT)}, {"path": str(STAGE_W6_CHECKPOINT)},
                          {"path": str(STAGE_W5_CHECKPOINT)})
"""The default members' checkpoints: the fingers' fine-tuning of stage w6, stage w6 and stage w5 of
the wider decoder."""

DEFAULT_VARIANCE_WEIGHT = 1667.0
"""The default members' lambda, 1 / 0.0006: 1 / sigma^2 with sigma^2 the decoders' per-pixel mean
squared error on fresh views, so that a pixel's variance is sigma^2 + V, its precision relative to
the paper's sigma^2 / (sigma^2 + V) (chosen on the settled shift over five trial seeds:
docs/decoder_training.md, "The members' variance")."""


class EnsembleModel(ForwardModel):
    """The weighted mean of the members' predictions (module docstring).

    members: ForwardModels with the same joint_names and image_shape; weights: w_k > 0, one per
    member (default equal). forward(mu (B, n) rad) -> (B, 1, 56, 80) in [0, 1]. `jacobian(mu)` gives
    g (B, P) and dg/dmu (B, P, n), the weighted mean of the members' (each from its own jacobian
    where it has one, e.g. ConvDecoder's), for the engine's Newton updates. variance_weight: lambda
    >= 0 (1 / intensity^2) of the module docstring, or None (off: the paper's likelihood);
    `jacobian_with_variance(mu)` adds V (B, P), `predict_with_variance(mu)` gives g and V alone.
    """

    def __init__(self, members: Sequence[ForwardModel], *, weights: Sequence[float] | str | None = None,
                 variance_weight: float | str | None = None):
        super().__init__()
        members = check_members(members)
        weights = member_floats([1.0] * len(members) if weights is None else weights, "weights", len(members))
        if not all(w > 0 and w < float("inf") for w in weights):
            raise ValueError(f"Expected weights > 0 and finite; got {weights}")
        self.joint_names = tuple(members[0].joint_names)
        self.image_shape = tuple(members[0].image_shape)
        self.members = torch.nn.ModuleList(members)
        total = sum(weights)
        self.weights = tuple(w / total for w in weights)
        self.variance_weight = check_variance_weight(variance_weight, len(members))

    def predict(self, mu: torch.Tensor) -> torch.Tensor:
        """mu (B, n) rad -> the weighted mean of the members' images (B, 1, H, W) in [0, 1]."""
        return sum(w * m(mu) for w, m in zip(self.weights, self.members))

    def predict_with_variance(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(g (B, 1, H, W), V (B, 1, H, W)): the mean and the members' weighted variance about it at
        mu (B, n) rad, forward passes only."""
        predictions = [m(mu) for m in self.members]
        g = sum(w * g_k for w, g_k in zip(self.weights, predictions))
        return g, sum(w * (g_k - g) ** 2 for w, g_k in zip(self.weights, predictions))

    def jacobian(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(g (B, P), dg/dmu (B, P, n) per rad), P = H * W: the weighted mean of the members'."""
        g, jac, _ = self._members_jacobians(mu, variance=False)
        return g, jac

    def jacobian_with_variance(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(g (B, P), dg/dmu (B, P, n), V (B, P)): the mean, its Jacobian and the members' weighted
        variance about the mean at mu (B, n) rad, from one pass of each member."""
        return self._members_jacobians(mu, variance=True)

    def _members_jacobians(self, mu: torch.Tensor, *, variance: bool):
        mu = self.check_mu(mu)
        g, jac, predictions = 0.0, 0.0, []
        for w, member in zip(self.weights, self.members):
            g_k, jac_k = jacobian_forward(member, mu)
            g, jac = g + w * g_k, jac + w * jac_k
            predictions.append(g_k)
        if not variance:
            return g, jac, None
        return g, jac, sum(w * (g_k - g) ** 2 for w, g_k in zip(self.weights, predictions))


def variance_precision(variance: torch.Tensor, variance_weight: float, smooth=None) -> torch.Tensor:
    """1 / (1 + lambda B V): each pixel's precision on the (blurred) error, the shape of the variance V
    (B, C, H, W) intensity^2; smooth: the error's low-pass B (image_blur.GaussianBlur; None: none)."""
    return 1.0 / (1.0 + variance_weight * (variance if smooth is None else smooth(variance)))


def check_variance_weight(value, members: int) -> float | None:
    """lambda as a float >= 0 (a number or a command-line string), or None (off); ValueError otherwise,
    and for an ensemble of one member, which has no variance."""
    if value is None:
        return None
    try:
        weight = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError):
        weight = math.nan
    if not (math.isfinite(weight) and weight >= 0):
        raise ValueError(f"Expected variance_weight a finite number >= 0 (1 / intensity^2, e.g. 1500) or None; "
                         f"got {value!r}")
    if members < 2:
        raise ValueError(f"Expected two or more members with variance_weight (one has no variance); got {members}")
    return weight


def load_ensemble(*, members: str | Sequence[str] = DEFAULT_MEMBERS, weights=None, variance_weight=None,
                  **member_options) -> EnsembleModel:
    """The registry's "ensemble": the mean of the named forward models' predictions, with `weights`
    (a sequence or an 'a,b' string; default equal) and `variance_weight` (EnsembleModel's).
    member_options "MEMBER.KEY": VALUE go to load_forward_model(NAME, KEY=VALUE), MEMBER a member's name or its position from 0, e.g.
    {"1.path": "runs/x/best.pt"}; without any, the default members are three shipped wider
    decoders (`decoder_sim_w2_fingers.pt`, stage w6 `decoder_sim_w2_stage_w6.pt` and stage w5
    `decoder_sim_w2_stage_w5.pt`), with variance_weight DEFAULT_VARIANCE_WEIGHT unless given (0: the
    plain mean)."""
    names = member_names(members, "ensemble")
    per_member = split_member_options(names, member_options, "ensemble", ("members", "weights", "variance_weight"))
    if tuple(names) == DEFAULT_MEMBERS and not any(per_member):
        per_member = [dict(options) for options in DEFAULT_MEMBER_OPTIONS]
        variance_weight = DEFAULT_VARIANCE_WEIGHT if variance_weight is None else variance_weight
    return EnsembleModel(load_members(names, per_member), weights=weights, variance_weight=variance_weight)
