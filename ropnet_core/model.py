"""ROPNet: context-guided module, Transformer-based feature matching removal, weighted SVD.

The stages follow the paper section by section:

* :class:`ContextGuidedModule` (Sec. 3.2, App. A): a shared PointNet encoder, the transformation
  decoder regressing (q0, t0) from the concatenated global features, and the overlap decoder on
  ``[F_X, r(g_X), r(g_Y), r(g_X - g_Y)]`` followed by a softmax.
* :class:`PPFEmbedding` (Sec. 3.3): ``max_k mu([m_i, m_i - x, PPF_i])`` over the k nearest
  neighbours within a radius.
* :class:`PointTransformer` (Sec. 3.3, App. A): four offset-attention blocks with Group
  Normalisation whose outputs are concatenated and L2-normalised.
* :class:`ROPNet`: top-N1 by overlap score, top-prob by best similarity, top-k weighted
  correspondences, weighted SVD weighted by the overlap scores; ``R = R1 R0``, ``t = R1 t0 + t1``;
  target features are computed once and reused across TFMR iterations.

Tensors are channels-last, ``(B, N, C)``, so every per-point layer is a single matmul.
"""

from __future__ import annotations

import copy
import os
import shutil
from dataclasses import dataclass
from itertools import pairwise

import torch
import torch.nn.functional as F
from torch import nn

from ropnet_core import geometry
from ropnet_core.config import CGConfig, ModelConfig, TFMRConfig
from ropnet_core.errors import InputError
from ropnet_core.frames import canonical_frame

__all__ = [
    'ContextGuidedModule',
    'PPFEmbedding',
    'PointTransformer',
    'ROPNet',
    'ROPNetOutput',
    'bf16_inference_copy',
    'compile_network',
    'validate_clouds',
]

MIN_POINTS = 8
"""Fewest points per cloud the network accepts."""


@dataclass
class ROPNetOutput:
    """What one forward pass returns.

    Attributes:
        T_target_source: (B, 4, 4) final transform mapping source points into the target frame.
        transforms: accumulated transforms after each stage: ``[T0 (CG), T after TFMR 1, ...]``.
        overlap_src: (B, N) overlap score O_X in [0, 1].
        overlap_tgt: (B, M) overlap score O_Y in [0, 1]; None when the forward pass was asked
            not to compute it (``target_overlap=False``; the pose does not use it).
        overlap_logits_src: (B, N, 2) logits behind O_X (class 1 = overlapping).
        overlap_logits_tgt: (B, M, 2) logits behind O_Y, or None like ``overlap_tgt``.
        representative_idx: (B, K) indices into the source of the points kept by FMR in the last
            iteration (with ``num_iters=0``, the CG module's top-N1 points).
        similarity: (B, N1, M) similarity of the top-N1 source points to every target point in
            the last iteration; only kept in training mode, for dense supervision.
        similarity_idx: (B, N1) source indices of the rows of ``similarity``.
    """

    T_target_source: torch.Tensor
    transforms: list[torch.Tensor]
    overlap_src: torch.Tensor
    overlap_tgt: torch.Tensor | None
    overlap_logits_src: torch.Tensor
    overlap_logits_tgt: torch.Tensor | None
    representative_idx: torch.Tensor
    similarity: torch.Tensor | None = None
    similarity_idx: torch.Tensor | None = None


def validate_clouds(src: torch.Tensor, tgt: torch.Tensor) -> None:
    """Raise :class:`InputError` unless both clouds are finite (B, N, 6) tensors of one batch,
    or the target is one (1, M, 6) cloud shared by every source."""
    for name, cloud in (('source', src), ('target', tgt)):
        if not isinstance(cloud, torch.Tensor):
            raise InputError(f'{name} must be a torch.Tensor, got {type(cloud).__name__}')
        if cloud.dim() != 3 or cloud.shape[-1] != 6:
            raise InputError(
                f'{name} must have shape (B, N, 6) (xyz + normals), got {tuple(cloud.shape)}'
            )
        if cloud.shape[1] < MIN_POINTS:
            raise InputError(
                f'{name} has {cloud.shape[1]} points; ROPNet needs at least {MIN_POINTS}'
            )
        if not torch.isfinite(cloud).all():
            raise InputError(f'{name} contains NaN or Inf values')
    if src.shape[0] != tgt.shape[0] and tgt.shape[0] != 1:
        raise InputError(
            f'batch sizes differ: source {src.shape[0]}, target {tgt.shape[0]} '
            '(a target batch of 1 is shared by every source)'
        )


def _full_precision(like: torch.Tensor) -> torch.autocast:
    """Context that turns autocast off: geometry (transforms, SVD, distances) stays in fp32."""
    return torch.autocast(like.device.type, enabled=False)


def _mlp(channels: tuple[int, ...], in_channels: int, last_relu: bool) -> nn.Sequential:
    """Per-point MLP (a 1x1 Conv1d is a Linear in channels-last layout), no normalisation.

    Layers followed by a ReLU get He (Kaiming) initialisation. With torch's default
    initialisation each unnormalised ReLU layer shrinks the activations' variance about six-fold,
    so after the encoder's five layers the max-pooled global features hardly vary between clouds:
    the decoders then see a constant, the CG module learns nothing and its last layer's units die.
    """
    layers: list[nn.Module] = []
    for i, out_channels in enumerate(channels):
        linear = nn.Linear(in_channels, out_channels)
        layers.append(linear)
        if last_relu or i < len(channels) - 1:
            nn.init.kaiming_normal_(linear.weight, nonlinearity='relu')
            nn.init.zeros_(linear.bias)
            layers.append(nn.ReLU(inplace=True))
        in_channels = out_channels
    return nn.Sequential(*layers)


class ContextGuidedModule(nn.Module):
    """CG module: initial pose (q0, t0) and overlap scores from a shared PointNet encoder."""

    def __init__(self, config: CGConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = _mlp(config.encoder_channels, config.in_channels, last_relu=True)
        feat = config.encoder_channels[-1]
        self.transform_decoder = _mlp(config.transform_decoder_channels, 2 * feat, last_relu=False)
        self.overlap_decoder = _mlp(config.overlap_decoder_channels, 4 * feat, last_relu=False)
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
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Initial pose and overlap logits.

        Args:
            src_xyz: (B, N, 3) source points X.
            tgt_xyz: (B, M, 3) target points Y, or (1, M, 3): one target for every source,
                encoded once.
            target_overlap: also decode the target's overlap logits (the loss needs them; the
                pose does not).

        Returns:
            R0 (B, 3, 3), t0 (B, 3), logits_src (B, N, 2), logits_tgt (B, M, 2) or None.
        """
        batch = src_xyz.shape[0]
        f_src = self.encoder(src_xyz)
        f_tgt = self.encoder(tgt_xyz)
        # max(), not amax(): amax's backward divides by the count of elements equal to the
        # maximum, and a compiled graph that recomputes them in another precision can count none.
        g_src = f_src.max(dim=1).values
        g_tgt = f_tgt.max(dim=1).values.expand(batch, -1)
        f_tgt = f_tgt.expand(batch, -1, -1)
        v = self.transform_decoder(torch.cat([g_src, g_tgt], dim=-1)).float()
        quat = v[:, :4] / v[:, :4].norm(dim=-1, keepdim=True).clamp_min(1e-8)
        with _full_precision(quat):
            rot0 = geometry.quat_to_rotmat(quat)
        logits_src = self._overlap_logits(f_src, g_src, g_tgt)
        if not target_overlap:
            return rot0, v[:, 4:], logits_src.float(), None
        logits_tgt = self._overlap_logits(f_tgt, g_tgt, g_src)
        return rot0, v[:, 4:], logits_src.float(), logits_tgt.float()


class ChannelsFirstLinear(nn.Linear):
    """A ``nn.Linear`` applied to channels-first input ``(B, C_in, L) -> (B, C_out, L)``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.weight.expand(x.shape[0], -1, -1)
        if self.bias is None:
            return torch.bmm(weight, x)
        return torch.baddbmm(self.bias[None, :, None], weight, x)


class PPFEmbedding(nn.Module):
    """Local features ``max_k mu([m_i, m_i - x, PPF_i])`` (Sec. 3.3, after RPMNet).

    The per-neighbour tensors, the largest activations of the network, are neighbour-major in
    one of two layouts, the same function in each:

    - in training (gradients enabled), channels-first ``(B, C, k * N)``: Group Normalisation
      runs as torch's contiguous kernel, whose backward is about three times faster on a CPU
      than the channels-last one's, and the max over the k neighbours reduces k contiguous rows
      of N;
    - at inference, channels-last ``(B, k, N, C)``: the layers are row-major GEMMs, in bf16 about
      twice as fast on a CPU as ``W @ X`` with a broadcast bias; Group Normalisation runs as the
      channels-last kernel on a ``(B, C, k, N)`` view, and the max reduces k contiguous blocks
      of ``N * C`` (the network's forward pass about 10 % faster, benchmarks/bench_model.py).
    """

    def __init__(self, config: TFMRConfig) -> None:
        super().__init__()
        self.config = config
        channels = config.local_channels
        self.first = nn.Linear(10, channels[0])
        self.first_norm = nn.GroupNorm(config.group_norm_groups, channels[0])
        layers: list[nn.Module] = []
        for c_in, c_out in pairwise(channels):
            layers += [
                ChannelsFirstLinear(c_in, c_out),
                nn.GroupNorm(config.group_norm_groups, c_out),
                nn.ReLU(inplace=True),
            ]
        self.rest = nn.Sequential(*layers)

    @staticmethod
    def point_pair_features(
        xyz: torch.Tensor, normals: torch.Tensor, nbr_idx: torch.Tensor
    ) -> torch.Tensor:
        """PPF of every point with its neighbours, neighbour-major rows.

        PPFs are invariant under rigid motions, so they are computed once per cloud and reused by
        every TFMR iteration.

        Args:
            xyz, normals: (B, N, 3).
            nbr_idx: (B, N, k).

        Returns:
            (B, k, N, 4) float32 (``[:, j, i]`` is point i with its j-th neighbour).
        """
        with _full_precision(xyz), torch.no_grad():
            ppf = geometry.point_pair_features(
                xyz.float(),
                normals.float(),
                geometry.gather_points(xyz.float(), nbr_idx),
                geometry.gather_points(normals.float(), nbr_idx),
            )
        return ppf.transpose(1, 2).contiguous()

    def forward(self, xyz: torch.Tensor, nbr_idx: torch.Tensor, ppf: torch.Tensor) -> torch.Tensor:
        """Per-point local feature.

        Args:
            xyz: (B, N, 3) points in the current frame.
            nbr_idx: (B, N, k) neighbour indices (ball query).
            ppf: (B, k, N, 4) from :meth:`point_pair_features`.

        Returns:
            (B, C_p, N) features, channels-first (at inference a transposed view).
        """
        # The first layer is linear in [m, m - x, ppf]:
        # W_m m + W_d (m - x) = (W_m + W_d) m - W_d x, so the coordinate terms are projected once
        # per point and gathered, not once per neighbour pair.
        w_m, w_d, w_p = self.first.weight.split([3, 3, 4], dim=1)
        per_point = F.linear(xyz, w_m + w_d)  # (B, N, C)
        centre = F.linear(xyz, w_d, -self.first.bias)
        if torch.is_grad_enabled():
            return self._channels_first(per_point, centre, nbr_idx, ppf, w_p)
        h = geometry.gather_points(per_point, nbr_idx.transpose(1, 2)) - centre[:, None]
        h = h + F.linear(ppf.to(h.dtype), w_p.to(h.dtype))
        h = F.relu(self._norm_rows(self.first_norm, h), inplace=True)
        for layer in self.rest:
            if isinstance(layer, nn.GroupNorm):
                h = self._norm_rows(layer, h)
            elif isinstance(layer, nn.Linear):
                h = F.linear(h, layer.weight, layer.bias)
            else:
                h = layer(h)
        return h.amax(dim=1).transpose(1, 2)  # max()'s values, faster without the indices

    def _channels_first(
        self,
        per_point: torch.Tensor,
        centre: torch.Tensor,
        nbr_idx: torch.Tensor,
        ppf: torch.Tensor,
        w_p: torch.Tensor,
    ) -> torch.Tensor:
        """The training layout: per_point, centre (B, N, C) first-layer terms, ppf (B, k, N, 4),
        w_p (C, 4) -> (B, C_p, N)."""
        batch, n, k = nbr_idx.shape
        per_point, centre = per_point.transpose(1, 2), centre.transpose(1, 2)
        channels = per_point.shape[1]
        flat_idx = nbr_idx.transpose(1, 2).reshape(batch, 1, k * n).expand(-1, channels, -1)
        h = torch.gather(per_point, 2, flat_idx).view(batch, channels, k, n) - centre[:, :, None]
        ppf = ppf.permute(0, 3, 1, 2).reshape(batch, 4, k * n)
        h = h + torch.matmul(w_p.to(h.dtype), ppf.to(h.dtype)).view(batch, channels, k, n)
        h = F.relu(self.first_norm(h.view(batch, channels, k * n)), inplace=True)
        h = self.rest(h)
        # max() rather than amax() under autograd: see ContextGuidedModule.forward.
        return h.view(batch, h.shape[1], k, n).max(dim=2).values

    @staticmethod
    def _norm_rows(norm: nn.GroupNorm, h: torch.Tensor) -> torch.Tensor:
        """Group Normalisation of (B, k, N, C) rows over their channels, through the
        channels-last (B, C, k, N) view; the result is (B, k, N, C) again."""
        return norm(h.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)


class OffsetAttention(nn.Module):
    """Offset-attention block (PCT): ``x + LBR(x - attention(x))``, channels-first.

    Row softmax, then column normalisation of the attention map, as in the paper's
    ``s_i = norm(softmax(Q K^T))``; ``F^{i+1} = s_i V``.
    """

    def __init__(self, channels: int, qk_channels: int, groups: int) -> None:
        super().__init__()
        self.q = ChannelsFirstLinear(channels, qk_channels, bias=False)
        self.k = ChannelsFirstLinear(channels, qk_channels, bias=False)
        self.v = ChannelsFirstLinear(channels, channels)
        self.trans = ChannelsFirstLinear(channels, channels)
        self.norm = nn.GroupNorm(groups, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x (B, C, N). Returns: (B, C, N)."""
        energy = self.q(x).transpose(1, 2) @ self.k(x)
        attention = torch.softmax(energy, dim=-1)
        # Column normalisation, applied after the product: V (A / colsum) = (V A) / colsum, and
        # the column sums come out of the same matmul as a row of ones appended to V, which
        # saves two passes over the N x N map.
        v = self.v(x)
        ones = torch.ones_like(v[:, :1])
        product = torch.cat([v, ones], dim=1) @ attention
        attended = product[:, :-1] / (1e-9 + product[:, -1:])
        return x + F.relu(self.norm(self.trans(x - attended)))


class PointTransformer(nn.Module):
    """PPF embedding, then offset-attention blocks; outputs concatenated and L2-normalised."""

    def __init__(self, config: TFMRConfig) -> None:
        super().__init__()
        self.embedding = PPFEmbedding(config)
        c_in = config.local_channels[-1]
        c = config.attention_channels
        self.input_proj = nn.Identity() if c_in == c else ChannelsFirstLinear(c_in, c)
        self.blocks = nn.ModuleList(
            OffsetAttention(c, max(1, c // config.qk_reduction), config.group_norm_groups)
            for _ in range(config.num_attention_blocks)
        )

    def forward(
        self, xyz: torch.Tensor, nbr_idx: torch.Tensor, ppf: torch.Tensor, unit: bool = True
    ) -> torch.Tensor:
        """Per-point features of one cloud.

        Args:
            xyz: (B, N, 3) points in the current frame.
            nbr_idx: (B, N, k) neighbour indices.
            ppf: (B, k, N, 4) point pair features (:meth:`PPFEmbedding.point_pair_features`).
            unit: L2-normalise the features in float32; False returns the blocks' outputs as
                they are, in the compute dtype (bf16 under autocast).

        Returns:
            (B, N, blocks * C) features, contiguous; unit-length float32 when ``unit``.
        """
        x = self.input_proj(self.embedding(xyz, nbr_idx, ppf))
        outputs = []
        for block in self.blocks:
            x = block(x)
            outputs.append(x)
        # Point-major: the concatenation writes the transposed blocks, the norm reduces the
        # innermost dimension and the feature matching gathers whole rows (normalising the
        # channels-first layout over its strided dimension cost twice as much on a CPU).
        features = torch.cat([x.transpose(1, 2) for x in outputs], dim=2)
        return F.normalize(features.float(), dim=-1) if unit else features


def _inverse_norms(features: torch.Tensor) -> torch.Tensor:
    """1 / max(|f|, 1e-12) of every row, as ``F.normalize`` divides, in float32. The norm is
    accumulated in float32 and rounded to the features' dtype once (bf16 under autocast: the
    same relative rounding, 2^-9, as the similarity's own), which spares a float32 copy of the
    features. Args: (B, N, C). Returns: (B, N) float32."""
    norms = torch.linalg.vector_norm(features, dim=-1).float()
    return norms.clamp_min(1e-12).reciprocal()


class ROPNet(nn.Module):
    """The whole network: CG module, then TFMR iterations with weighted SVD."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        if self.config.tfmr.neighbour_dilation < 1:
            raise InputError(
                'tfmr.neighbour_dilation must be at least 1, got '
                f'{self.config.tfmr.neighbour_dilation}'
            )
        self.cg = ContextGuidedModule(self.config.cg)
        self.transformer = PointTransformer(self.config.tfmr)

    def neighbours(self, xyz: torch.Tensor) -> torch.Tensor:
        """Ball-query neighbour lists, computed once per cloud (rigid motions keep them),
        dilated by ``tfmr.neighbour_dilation``.

        Args:
            xyz: (B, N, 3).

        Returns:
            (B, N, k) long indices, k = min(num_neighbors, N).
        """
        cfg = self.config.tfmr
        n = xyz.shape[1]
        k = min(cfg.num_neighbors, n)
        span = min(k * cfg.neighbour_dilation, n)
        with _full_precision(xyz):
            dist, idx = geometry.knn(xyz.float(), xyz.float(), span, search=cfg.neighbour_search)
        if span > k:
            # Ranks 0, d, 2d, ... (spread evenly over the span when the cloud is smaller).
            ranks = torch.arange(k, device=xyz.device) * span // k
            dist, idx = dist[..., ranks], idx[..., ranks]
        return geometry.ball_query_from_knn(dist, idx, cfg.radius)

    def forward(
        self,
        src: torch.Tensor,
        tgt: torch.Tensor,
        num_iters: int | None = None,
        neighbours: tuple[torch.Tensor, torch.Tensor] | None = None,
        target_overlap: bool = True,
    ) -> ROPNetOutput:
        """Register source to target.

        Args:
            src: (B, N, 6) source points X with unit normals.
            tgt: (B, M, 6) target points Y with unit normals, or (1, M, 6): one target shared
                by every source, whose encoding, neighbours and transformer features are then
                computed once (e.g. several copies of one source against one target).
            num_iters: TFMR iterations; default 1 in training mode, 2 in eval mode (paper).
                0 runs the CG module alone (``transforms`` holds T0 only), e.g. to train it
                first.
            neighbours: optional precomputed :meth:`neighbours` of source and target, (B, N, k)
                and (B, M, k), e.g. from DataLoader workers, to keep them off the critical path.
            target_overlap: compute the target's overlap scores O_Y (the loss needs them; the
                pose does not, and skipping them saves a per-point decoder at inference).

        Returns:
            :class:`ROPNetOutput`; ``T_target_source`` maps X into Y's frame.

        With ``config.frame == 'canonical'`` both clouds are first moved into the target's
        canonical frame ``C`` (:func:`ropnet_core.frames.canonical_frame`) and every estimate
        is mapped back, ``T = C^-1 T_c C``: the result no longer depends on the world frame the
        pair is given in. Neighbour lists, overlap scores and indices are frame-free.
        """
        validate_clouds(src, tgt)
        if self.config.frame == 'input':
            return self._register(src, tgt, num_iters, neighbours, target_overlap)
        with _full_precision(tgt):
            C = canonical_frame(tgt[..., :3].float())  # (B or 1, 4, 4)
            rotation = C[:, :3, :3].transpose(1, 2).to(src.dtype)
            offset = C[:, None, :3, 3].to(src.dtype)

            def into_canonical(cloud: torch.Tensor) -> torch.Tensor:
                xyz = cloud[..., :3] @ rotation + offset
                return torch.cat([xyz, cloud[..., 3:] @ rotation], dim=-1)

            src_c, tgt_c = into_canonical(src), into_canonical(tgt)
        output = self._register(src_c, tgt_c, num_iters, neighbours, target_overlap)
        with _full_precision(C):
            C_inv = geometry.se3_inverse(C)
            output.transforms = [C_inv @ T.float() @ C for T in output.transforms]
        output.T_target_source = output.transforms[-1]
        return output

    def _register(
        self,
        src: torch.Tensor,
        tgt: torch.Tensor,
        num_iters: int | None,
        neighbours: tuple[torch.Tensor, torch.Tensor] | None,
        target_overlap: bool,
    ) -> ROPNetOutput:
        """:meth:`forward` in the frame the clouds are given in."""
        cfg = self.config.tfmr
        training = self.training
        if num_iters is None:
            num_iters = cfg.iters_train if training else cfg.iters_test
        if num_iters < 0:
            raise InputError(f'num_iters must be at least 0, got {num_iters}')
        top_prob = cfg.top_prob_train if training else cfg.top_prob_test
        top_k = cfg.top_k_train if training else cfg.top_k_test

        src_xyz, src_normals = src[..., :3], src[..., 3:]
        tgt_xyz, tgt_normals = tgt[..., :3], tgt[..., 3:]

        # Context-guided module: T0 and overlap scores.
        rot, trans, logits_src, logits_tgt = self.cg(src_xyz, tgt_xyz, target_overlap)
        overlap_src = torch.softmax(logits_src, dim=-1)[..., 1]
        overlap_tgt = None if logits_tgt is None else torch.softmax(logits_tgt, dim=-1)[..., 1]
        transforms = [geometry.se3_from_rt(rot, trans)]
        n1 = min(cfg.top_n1, src.shape[1])
        idx1 = overlap_src.detach().topk(n1, dim=1).indices
        if num_iters == 0:
            return ROPNetOutput(
                T_target_source=transforms[0],
                transforms=transforms,
                overlap_src=overlap_src,
                overlap_tgt=overlap_tgt,
                overlap_logits_src=logits_src,
                overlap_logits_tgt=logits_tgt,
                representative_idx=idx1,
            )

        # Target features once; neighbour lists and PPFs once per cloud (rigid motions keep them).
        if neighbours is None:
            src_nbrs, tgt_nbrs = self.neighbours(src_xyz), self.neighbours(tgt_xyz)
        else:
            src_nbrs, tgt_nbrs = neighbours
            k = min(cfg.num_neighbors, src.shape[1])
            if src_nbrs.shape != (*src.shape[:2], k) or tgt_nbrs.shape[:2] != tgt.shape[:2]:
                raise InputError(
                    f'precomputed neighbours have shapes {tuple(src_nbrs.shape)} '
                    f'and {tuple(tgt_nbrs.shape)}; expected (B, N, {k})'
                )
        src_ppf = PPFEmbedding.point_pair_features(src_xyz, src_normals, src_nbrs)
        tgt_ppf = PPFEmbedding.point_pair_features(tgt_xyz, tgt_normals, tgt_nbrs)
        # Without gradients the features stay in the compute dtype and the similarity is scaled
        # by their inverse norms afterwards: cos = (f_x . f_y) / (|f_x| |f_y|), the same matrix
        # up to rounding without the float32 copies and divisions of the whole (N, blocks * C)
        # features (the forward pass about 8 % faster on a CPU in bf16; MODEL_CARD.md, session
        # 19). Training keeps the unit features, numerically as before.
        scaled = not torch.is_grad_enabled()
        if scaled:
            tgt_feats = self.transformer(tgt_xyz, tgt_nbrs, tgt_ppf, unit=False)
            tgt_inv = _inverse_norms(tgt_feats)
            # Columns once for every iteration's product (the matmul would copy them each time).
            tgt_cols = tgt_feats.transpose(1, 2).contiguous()
        else:
            tgt_feats = self.transformer(tgt_xyz, tgt_nbrs, tgt_ppf)

        # A shared target's features stay a batch of one (the similarity's matmul broadcasts);
        # its points are gathered per source.
        tgt_xyz = tgt_xyz.expand(src.shape[0], -1, -1)
        n2 = max(1, round(top_prob * n1))
        k = min(top_k, tgt.shape[1])
        similarity = None
        representative = idx1
        for _ in range(num_iters):
            # Transformer features of the currently transformed source X', then feature matching
            # removal: top-N1 by O_X, then top-prob by best similarity.
            with _full_precision(src_xyz):
                moved_xyz = geometry.transform_points((rot, trans), src_xyz)
            if scaled:
                src_feats = geometry.gather_points(
                    self.transformer(moved_xyz, src_nbrs, src_ppf, unit=False), idx1
                )
                sim1 = (
                    (src_feats @ tgt_cols)
                    * _inverse_norms(src_feats)[..., None]
                    * tgt_inv[:, None]
                )
            else:
                src_feats = self.transformer(moved_xyz, src_nbrs, src_ppf)
                sim1 = geometry.gather_points(src_feats, idx1) @ tgt_feats.transpose(1, 2)
            best = sim1.detach().amax(dim=-1)
            keep = best.topk(n2, dim=1).indices
            representative = torch.gather(idx1, 1, keep)
            sim2 = geometry.gather_points(sim1, keep)

            # Top-k weighted correspondences in the complete target.
            weights, cols = sim2.topk(k, dim=-1)
            with _full_precision(weights):
                weights = weights.float().clamp_min(1e-6)
                weights = weights / weights.sum(dim=-1, keepdim=True)
                matched = (geometry.gather_points(tgt_xyz, cols) * weights[..., None]).sum(dim=2)

                # Weighted SVD with the overlap scores as correspondence weights.
                rot_i, trans_i = geometry.weighted_kabsch(
                    geometry.gather_points(moved_xyz, representative),
                    matched,
                    torch.gather(overlap_src, 1, representative),
                )
                rot = rot_i @ rot
                trans = (rot_i @ trans[..., None])[..., 0] + trans_i
            transforms.append(geometry.se3_from_rt(rot, trans))
            similarity = sim1

        return ROPNetOutput(
            T_target_source=transforms[-1],
            transforms=transforms,
            overlap_src=overlap_src,
            overlap_tgt=overlap_tgt,
            overlap_logits_src=logits_src,
            overlap_logits_tgt=logits_tgt,
            representative_idx=representative,
            similarity=similarity if training else None,
            similarity_idx=idx1 if training else None,
        )


def bf16_inference_copy(model: nn.Module) -> nn.Module:
    """A copy of ``model`` for inference under bf16 autocast, its linear layers stored in bf16.

    Autocast casts every fp32 weight to bf16 on every call (about 3 % of a forward pass in a
    profile on a 2-core CPU; ``benchmarks/bench_registrar.py`` times both); stored in bf16 they
    are the same values cast once, so the copy's outputs under bf16 autocast are bit-identical
    to the original's. ``PPFEmbedding.first`` stays fp32: its weight blocks are summed before
    use, and a sum of bf16 blocks would round differently.
    Without autocast the copy cannot run (fp32 inputs, bf16 weights). ``model`` is unchanged;
    it is returned itself when it has no fp32 linear layer to convert (e.g. a test double).
    """

    def convertible(root: nn.Module) -> list[nn.Linear]:
        keep = {id(m.first) for m in root.modules() if isinstance(m, PPFEmbedding)}
        return [
            m
            for m in root.modules()
            if isinstance(m, nn.Linear) and id(m) not in keep and m.weight.dtype == torch.float32
        ]

    if not convertible(model):
        return model
    copied = copy.deepcopy(model)
    for module in convertible(copied):
        module.to(torch.bfloat16)
    return copied


def compile_network(model: ROPNet, device: torch.device) -> bool:
    """Compile the CG module and the transformer in place with ``torch.compile`` (inductor).

    ``nn.Module.compile`` keeps the parameters and state-dict keys, so checkpoints are the same
    with and without it. The neighbour search (scipy) and the feature matching removal stay
    eager. The first call of each compiled module compiles it (seconds to a minute; inductor
    caches the kernels on disk for later processes). On a CPU inductor needs a C++ compiler;
    without one nothing is compiled.

    Returns:
        Whether the modules were compiled.
    """
    if device.type == 'cpu' and not any(
        shutil.which(cxx) for cxx in (os.environ.get('CXX', ''), 'g++', 'c++', 'clang++') if cxx
    ):
        return False
    model.cg.compile()
    model.transformer.compile()
    return True
