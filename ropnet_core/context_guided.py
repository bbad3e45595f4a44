"""The context-guided (CG) module (Sec. 3.2, App. A): a shared PointNet encoder, the
transformation decoder regressing (q0, t0) from the concatenated global features, and the overlap
decoder on ``[F_X, r(g_X), r(g_Y), r(g_X - g_Y)]``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ropnet_core import geometry
from ropnet_core.config import CGConfig
from ropnet_core.layers import full_precision, mlp

__all__ = ['ContextGuidedModule']


class ContextGuidedModule(nn.Module):
    """CG module: initial pose (q0, t0) and overlap scores from a shared PointNet encoder.

    With ``invariant_channels`` (the rotation-invariant network, ``model.frame: invariant``) the
    encoder reads that many rotation-invariant channels per point instead of coordinates, and
    there is no transformation decoder: a pose cannot be regressed from invariant features, so
    :meth:`forward` returns no T0 and the caller starts from the centroid offset.
    """

    def __init__(self, config: CGConfig, invariant_channels: int | None = None) -> None:
        super().__init__()
        self.config = config
        self.invariant = invariant_channels is not None
        in_channels = invariant_channels if self.invariant else config.in_channels
        self.encoder = mlp(config.encoder_channels, in_channels, last_relu=True)
        feat = config.encoder_channels[-1]
        if self.invariant:
            self.overlap_decoder = mlp(config.overlap_decoder_channels, 4 * feat, last_relu=False)
            return
        self.transform_decoder = mlp(config.transform_decoder_channels, 2 * feat, last_relu=False)
        self.overlap_decoder = mlp(config.overlap_decoder_channels, 4 * feat, last_relu=False)
        # Start from the identity pose: a random quaternion would make the first updates fight
        # the TFMR module's correspondences.
        last = self.transform_decoder[-1]
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))

    def _overlap_logits(
        self, feats: torch.Tensor, g_self: torch.Tensor, g_other: torch.Tensor
    ) -> torch.Tensor:
        """Overlap decoder on ``[F, r(g_self), r(g_other), r(g_self - g_other)]``.

        Args:
            feats: (B, N, C) per-point encoder features.
            g_self, g_other: (B, C) global features of this cloud and of the other one.

        Returns:
            (B, N, 2) logits.
        """
        first = self.overlap_decoder[0]
        rest = self.overlap_decoder[1:]
        if not self.config.factorized_overlap_decoder:
            n = feats.shape[1]
            fused = torch.cat(
                [
                    feats,
                    g_self[:, None].expand(-1, n, -1),
                    g_other[:, None].expand(-1, n, -1),
                    (g_self - g_other)[:, None].expand(-1, n, -1),
                ],
                dim=-1,
            )
            return rest(first(fused))
        # Exact split of the first layer: W [F; g1; g2; g1 - g2] = W_F F + (W_1 g1 + ...), so the
        # per-cloud part is computed once instead of once per point.
        c = feats.shape[-1]
        w_f, w_s, w_o, w_d = first.weight.split(c, dim=1)
        per_cloud = (
            F.linear(g_self, w_s)
            + F.linear(g_other, w_o)
            + F.linear(g_self - g_other, w_d, first.bias)
        )
        return rest(F.linear(feats, w_f) + per_cloud[:, None])

    def forward(
        self, src_xyz: torch.Tensor, tgt_xyz: torch.Tensor, target_overlap: bool = True
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
        """Initial pose and overlap logits.

        Args:
            src_xyz: (B, N, 3) source points X; in the invariant module (B, N, C) invariant
                features of them.
            tgt_xyz: (B, M, 3) target points Y, or (1, M, 3): one target for every source,
                encoded once; in the invariant module (B or 1, M, C) features.
            target_overlap: also decode the target's overlap logits (the loss needs them; the
                pose does not).

        Returns:
            R0 (B, 3, 3), t0 (B, 3), logits_src (B, N, 2), logits_tgt (B, M, 2) or None;
            R0 and t0 are None in the invariant module.
        """
        batch = src_xyz.shape[0]
        f_src = self.encoder(src_xyz)
        f_tgt = self.encoder(tgt_xyz)
        # max(), not amax(): amax's backward divides by the count of elements equal to the
        # maximum, and a compiled graph that recomputes them in another precision can count none.
        g_src = f_src.max(dim=1).values
        g_tgt = f_tgt.max(dim=1).values.expand(batch, -1)
        f_tgt = f_tgt.expand(batch, -1, -1)
        if self.invariant:
            logits_src = self._overlap_logits(f_src, g_src, g_tgt).float()
            if not target_overlap:
                return None, None, logits_src, None
            return None, None, logits_src, self._overlap_logits(f_tgt, g_tgt, g_src).float()
        v = self.transform_decoder(torch.cat([g_src, g_tgt], dim=-1)).float()
        quat = v[:, :4] / v[:, :4].norm(dim=-1, keepdim=True).clamp_min(1e-8)
        with full_precision(quat):
            rot0 = geometry.quat_to_rotmat(quat)
        logits_src = self._overlap_logits(f_src, g_src, g_tgt)
        if not target_overlap:
            return rot0, v[:, 4:], logits_src.float(), None
        logits_tgt = self._overlap_logits(f_tgt, g_tgt, g_src)
        return rot0, v[:, 4:], logits_src.float(), logits_tgt.float()
