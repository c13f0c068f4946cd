"""Fusion of forward models: several models of one camera image, each an expert with its own precision.

The likelihood is a product of experts, so the visual free energy is a sum (an extension of the
paper's single g(mu), section 3.1):

    F_g = sum_k p_k ||B_k (x - g_k(mu))||^2 / (2 Sigma_v)

with p_k the relative precision of member k and B_k the Gaussian low-pass (std b_k pixels, 0:
none) through which it sees its error. The engine minimises it unchanged: it differentiates the
`likelihood` (a `FusedLikelihood`, the stacked channels sqrt(p_k) B_k g_k(mu), (B, K, H, W)) and
compares it with the observation mapped the same way (`FusedLikelihood.observe`). Members of
independent lineage (the learned decoder and the analytic silhouette) err at different views, so
the fused fixed point lies closer to the truth than either's (experiments/fusion_shift.py
measures it; docs/fusion.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .conv_decoder import STAGE_W5_CHECKPOINT
from .forward_model import ForwardModel
from .free_energy import jacobian_forward
from .image_blur import GaussianBlur
from .model_members import check_members, load_members, member_floats, member_names, split_member_options

DEFAULT_MEMBERS = ("decoder", "silhouette")
DEFAULT_PRECISIONS = (1.0, 0.1)
"""The best of 0.02 / 0.05 / 0.1 / 0.2 for the silhouette in perception's mean MAE on the tuning set
(seed 1, 50 cores x 2 tests, levels 1 and 2: `experiments/tune_params.py --model fusion
--model-option precisions=1,P`, docs/fusion.md); about the inverse ratio of the members' mean
squared residuals at the true poses (6.05e-5 for the width-2 decoder through its 2-px blur, 6.5e-4
for the silhouette)."""
DEFAULT_BLURS = (2.0, 0.0)
"""pixels: the decoder's benchmark perception blur; the silhouette sees its error unblurred."""
DEFAULT_ADAPT = True
"""Re-estimate the precisions at the settled belief (FusedModel's adapt_precisions): on the tuning
set it lowers the mean MAE at levels 1 and 2 (docs/fusion.md)."""
DEFAULT_DECODER_OPTIONS = {"path": str(STAGE_W5_CHECKPOINT)}
"""The default members' decoder, unless decoder options are given: the wider one of stage w5, whose
fusion is lower at level 2 than with stage w6 (README, fusion)."""


class FusedLikelihood(torch.nn.Module):
    """The fused likelihood in the engine's terms: forward(mu (B, n) rad) -> (B, K, H, W), channel k
    sqrt(p_k) B_k g_k(mu); `observe(x)` maps observations (B, 1, H, W) into the same channels;
    `jacobian(mu)` gives the channels (B, K*H*W) and their exact dg/dmu (B, K*H*W, n) from each
    member's own (jacobian_forward)."""

    def __init__(self, members: Sequence[ForwardModel], precisions: Sequence[float], blurs: Sequence[float],
                 adapt_precisions: bool = False):
        super().__init__()
        self.members = torch.nn.ModuleList(members)
        self.adapt_precisions = adapt_precisions
        self.joint_names = tuple(members[0].joint_names)
        self.image_shape = tuple(members[0].image_shape)
        self.precisions = tuple(precisions)
        self.blurs = tuple(blurs)
        self._filters = [GaussianBlur(b) if b > 0 else None for b in self.blurs]

    @property
    def device(self) -> torch.device:
        return self.members[0].device

    def _channel(self, k: int, image: torch.Tensor) -> torch.Tensor:
        blur = self._filters[k]
        return math.sqrt(self.precisions[k]) * (image if blur is None else blur(image))

    def observe(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) observations -> (B, K, H, W), channel k sqrt(p_k) B_k x."""
        return torch.cat([self._channel(k, x) for k in range(len(self.members))], dim=1)

    def forward(self, mu: torch.Tensor) -> torch.Tensor:
        return torch.cat([self._channel(k, m(mu)) for k, m in enumerate(self.members)], dim=1)

    def channel_weights(self, e: torch.Tensor) -> torch.Tensor | None:
        """With adapt_precisions, (B, K) weights on the channels of the error e (B, K, H, W) at a
        settled belief: each member's precision re-estimated from its own error there, relative to
        the channels' mean (mean_k mse_k / mse_k, so that p_k cancels and the overall scale stays),
        as perceive's Newton update applies them; None without."""
        if not self.adapt_precisions:
            return None
        mse = e.pow(2).flatten(2).mean(dim=2).clamp_min(torch.finfo(e.dtype).tiny)
        return mse.mean(dim=1, keepdim=True) / mse

    def jacobian(self, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        gs, jacs = [], []
        for k, member in enumerate(self.members):
            g, jac = jacobian_forward(member, mu)
            blur = self._filters[k]
            if blur is not None:
                jac = blur.jacobian(jac, (1, *self.image_shape))
            gs.append(self._channel(k, g.reshape(-1, 1, *self.image_shape)).flatten(1))
            jacs.append(math.sqrt(self.precisions[k]) * jac)
        return torch.cat(gs, dim=1), torch.cat(jacs, dim=1)


class FusedModel(ForwardModel):
    """Forward models of one image fused in the likelihood (module docstring).

    members: ForwardModels with the same joint_names and image_shape; precisions: p_k > 0, one
    per member (relative: the engine's Sigma_v scales them all); blurs: b_k >= 0 pixels, one per
    member. adapt_precisions: once a trial's belief has settled under these precisions,
    perception's Newton update re-estimates each member's there from its own error, p_k = 1 /
    mean((B_k (x - g_k(mu)))^2) (its Sigma_k at the free energy's optimum), and settles again with
    them: a member that fits a view badly counts less there (Newton only: the gradient update
    refuses it; the action's own terms keep `precisions`). forward(mu (B, n) rad) -> (B, 1, 56, 80) in
    [0, 1]: the precision-weighted mean of the members' predictions, the image the fusion expects
    (for plots); perception and action use `likelihood`, the sum of the members' free energies.
    """

    def __init__(self, members: Sequence[ForwardModel], *, precisions: Sequence[float], blurs: Sequence[float],
                 adapt_precisions: bool = False):
        super().__init__()
        members = check_members(members)
        precisions = member_floats(precisions, "precisions", len(members))
        blurs = member_floats(blurs, "blurs", len(members))
        if not all(math.isfinite(p) and p > 0 for p in precisions):
            raise ValueError(f"Expected precisions > 0; got {precisions}")
        if not all(math.isfinite(b) and b >= 0 for b in blurs):
            raise ValueError(f"Expected blurs >= 0 (pixels); got {blurs}")
        self.joint_names = tuple(members[0].joint_names)
        self.image_shape = tuple(members[0].image_shape)
        if not isinstance(adapt_precisions, bool):
            raise ValueError(f"Expected adapt_precisions a bool; got {adapt_precisions!r}")
        self.likelihood = FusedLikelihood(members, precisions, blurs, adapt_precisions)

    @property
    def members(self) -> torch.nn.ModuleList:
        """The member ForwardModels (those of `likelihood`)."""
        return self.likelihood.members

    def predict(self, mu: torch.Tensor) -> torch.Tensor:
        """mu (B, n) rad -> the precision-weighted mean of the members' images (B, 1, H, W) in
        [0, 1], for plots; perception compares the images through `likelihood`."""
        weights = self.likelihood.precisions
        total = sum(w * m(mu) for w, m in zip(weights, self.members))
        return total / sum(weights)


def _flag(value, name: str) -> bool:
    """A bool, or its command-line spelling (on/off, true/false, yes/no, 1/0)."""
    if isinstance(value, bool):
        return value
    spelled = {"on": True, "true": True, "yes": True, "1": True, "off": False, "false": False, "no": False, "0": False}
    if not isinstance(value, str) or value.strip().lower() not in spelled:
        raise ValueError(f"Expected {name} on or off (a bool, or on/off, true/false, yes/no, 1/0); got {value!r}")
    return spelled[value.strip().lower()]


def load_fusion(*, members: str | Sequence[str] = DEFAULT_MEMBERS, precisions=None, blurs=None,
                adapt_precisions=DEFAULT_ADAPT, **member_options) -> FusedModel:
    """The registry's "fusion": the named forward models (default: the decoder and the silhouette)
    fused with `precisions` and `blurs` (sequences or 'a,b' strings; default DEFAULT_PRECISIONS and
    DEFAULT_BLURS for the default members, else 1 and 0 each). member_options "MEMBER.KEY": VALUE go
    to load_forward_model(NAME, KEY=VALUE), MEMBER a member's name or its position from 0 (which
    tells apart members of one name), e.g. {"decoder.path": "runs/x/best.pt"} or, with members
    "decoder,decoder", {"1.path": "runs/x/best.pt"}; the default members' decoder without any is
    the wider one of stage w5 (DEFAULT_DECODER_OPTIONS)."""
    names = member_names(members, "fusion")
    per_member = split_member_options(names, member_options, "fusion",
                                      ("members", "precisions", "blurs", "adapt_precisions"))
    default = tuple(names) == DEFAULT_MEMBERS
    if default and not per_member[0]:
        per_member[0] = dict(DEFAULT_DECODER_OPTIONS)
    if precisions is None:
        precisions = DEFAULT_PRECISIONS if default else [1.0] * len(names)
    if blurs is None:
        blurs = DEFAULT_BLURS if default else [0.0] * len(names)
    models = load_members(names, per_member)
    return FusedModel(models, precisions=precisions, blurs=blurs,
                      adapt_precisions=_flag(adapt_precisions, "adapt_precisions"))
