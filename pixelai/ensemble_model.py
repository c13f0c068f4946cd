"""An ensemble of forward models: one g(mu), the weighted mean of the members' predicted images.

    g(mu) = sum_k w_k g_k(mu) / sum_k w_k

Unlike the fusion (pixelai.fused_model, a sum of the members' free energies), the ensemble is a
single model of the image, so the engine, the benchmark and the plots treat it like any other.
Decoders trained apart err differently at a view; their mean errs less where it matters to
perception (docs/decoder_training.md, "An ensemble of decoders"). The registry's "ensemble"
defaults to the two shipped wider decoders, stages w6 and w5.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .conv_decoder import SHIPPED_CHECKPOINTS, STAGE_W5_CHECKPOINT
from .forward_model import ForwardModel
from .free_energy import jacobian_forward
from .model_members import check_members, load_members, member_floats, member_names, split_member_options

DEFAULT_MEMBERS = ("decoder", "decoder")


DEFAULT_MEMBER_OPTIONS = ({"path": str(SHIPPED_CHECKPOINTS[2])}, {"path": str(STAGE_W5_CHECKPOINT)})
"""The default members' checkpoints: stages w6 and w5 of the wider decoder."""


class EnsembleModel(ForwardModel):
    """The weighted mean of the members' predictions (module docstring).

    members: ForwardModels with the same joint_names and image_shape; weights: w_k > 0, one per
    member (default equal). forward(mu (B, n) rad) -> (B, 1, 56, 80) in [0, 1]. `jacobian(mu)` gives
    g (B, P) and dg/dmu (B, P, n), the weighted mean of the members' (each from its own jacobian
    where it has one, e.g. ConvDecoder's), for the engine's Newton updates.
    """

    def __init__(self, members: Sequence[ForwardModel], *, weights: Sequence[float] | str | None = None):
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

    def predict(self, mu: torch.Tensor) -> torch.Tensor:
        return sum(w * m(mu) for w, m in zip(self.weights, self.members))

    def jacobian(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu = self.check_mu(mu)
        g, jac = 0.0, 0.0
        for w, member in zip(self.weights, self.members):
            g_k, jac_k = jacobian_forward(member, mu)
            g, jac = g + w * g_k, jac + w * jac_k
        return g, jac


def load_ensemble(*, members: str | Sequence[str] = DEFAULT_MEMBERS, weights=None, **member_options) -> EnsembleModel:
    """The registry's "ensemble": the mean of the named forward models' predictions, with `weights`
    (a sequence or an 'a,b' string; default equal). member_options "MEMBER.KEY": VALUE go to
    load_forward_model(NAME, KEY=VALUE), MEMBER a member's name or its position from 0, e.g.
    {"1.path": "runs/x/best.pt"}; without any, the default members are the two shipped wider
    decoders (stage w6, `decoder_sim_w2.pt`, and stage w5, `decoder_sim_w2_stage_w5.pt`)."""
    names = member_names(members, "ensemble")
    per_member = split_member_options(names, member_options, "ensemble", ("members", "weights"))
    if tuple(names) == DEFAULT_MEMBERS and not any(per_member):
        per_member = [dict(options) for options in DEFAULT_MEMBER_OPTIONS]
    return EnsembleModel(load_members(names, per_member), weights=weights)
