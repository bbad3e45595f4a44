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

Tensors are channels-last, ``(B, N, C)``, so every per-point layer is a single matmul. The CG
module is in :mod:`ropnet_core.context_guided`, the PPF embedding and the transformer in
:mod:`ropnet_core.point_transformer`; this module wires them together and re-exports them.
"""

from __future__ import annotations

import copy
import os
import shutil
from dataclasses import dataclass

import torch
from torch import nn

from ropnet_core import geometry
from ropnet_core.config import ModelConfig
from ropnet_core.context_guided import ContextGuidedModule
from ropnet_core.errors import InputError
from ropnet_core.frames import canonical_frame
from ropnet_core.layers import full_precision
from ropnet_core.point_transformer import PointTransformer, PPFEmbedding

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
        invariant = self.config.frame == 'invariant'
        self.cg = ContextGuidedModule(
            self.config.cg, self.config.tfmr.local_channels[-1] if invariant else None
        )
        self.transformer = PointTransformer(self.config.tfmr, invariant)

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
        with full_precision(xyz):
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
        pair is given in. Neighbour lists, overlap scores and indices are frame-free. With
        ``'invariant'`` the features are rotation-invariant (PPFs only) and the estimate is
        equivariant without a frame.
        """
        validate_clouds(src, tgt)
        if self.config.frame == 'invariant':
            return self._register_invariant(src, tgt, num_iters, neighbours, target_overlap)
        if self.config.frame == 'input':
            return self._register(src, tgt, num_iters, neighbours, target_overlap)
        with full_precision(tgt):
            C = canonical_frame(tgt[..., :3].float())  # (B or 1, 4, 4)
            rotation = C[:, :3, :3].transpose(1, 2).to(src.dtype)
            offset = C[:, None, :3, 3].to(src.dtype)

            def into_canonical(cloud: torch.Tensor) -> torch.Tensor:
                xyz = cloud[..., :3] @ rotation + offset
                return torch.cat([xyz, cloud[..., 3:] @ rotation], dim=-1)

            src_c, tgt_c = into_canonical(src), into_canonical(tgt)
        output = self._register(src_c, tgt_c, num_iters, neighbours, target_overlap)
        with full_precision(C):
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
        num_iters = _checked_iterations(num_iters, cfg.iters_train if training else cfg.iters_test)
        src_xyz, src_normals = src[..., :3], src[..., 3:]
        tgt_xyz, tgt_normals = tgt[..., :3], tgt[..., 3:]

        cg = self._context_guided(src_xyz, tgt_xyz, target_overlap)
        rot, trans = cg.rot, cg.trans
        transforms = [geometry.se3_from_rt(rot, trans)]
        if num_iters == 0:
            return cg.output(transforms, cg.top_idx)

        # Target features once; neighbour lists and PPFs once per cloud (rigid motions keep them).
        src_nbrs, tgt_nbrs = self._checked_neighbours(src_xyz, tgt_xyz, neighbours)
        src_ppf = PPFEmbedding.point_pair_features(src_xyz, src_normals, src_nbrs)
        tgt_ppf = PPFEmbedding.point_pair_features(tgt_xyz, tgt_normals, tgt_nbrs)
        target = self._target_features(tgt_xyz, tgt_nbrs, tgt_ppf)
        # A shared target's features stay a batch of one (the similarity's matmul broadcasts);
        # its points are gathered per source.
        tgt_xyz = tgt_xyz.expand(src.shape[0], -1, -1)
        n2, k = self._matching_sizes(cg.top_idx.shape[1], tgt.shape[1])
        similarity = None
        representative = cg.top_idx
        for _ in range(num_iters):
            with full_precision(src_xyz):
                moved_xyz = geometry.transform_points((rot, trans), src_xyz)
            similarity = self._similarity(moved_xyz, src_nbrs, src_ppf, cg.top_idx, target)
            representative, weights, cols = _feature_matching_removal(
                similarity, cg.top_idx, n2, k
            )
            rot, trans = _weighted_svd_update(
                moved_xyz, tgt_xyz, representative, weights, cols, cg.overlap_src, rot, trans
            )
            transforms.append(geometry.se3_from_rt(rot, trans))
        if not training:
            return cg.output(transforms, representative)
        return cg.output(transforms, representative, similarity, cg.top_idx)

    def _register_invariant(
        self,
        src: torch.Tensor,
        tgt: torch.Tensor,
        num_iters: int | None,
        neighbours: tuple[torch.Tensor, torch.Tensor] | None,
        target_overlap: bool,
    ) -> ROPNetOutput:
        """:meth:`forward` with rotation-invariant features: each cloud's transformer runs once,
        its PPF embedding also feeds the CG module's encoder, T0 is the centroid offset, and the
        similarity, which no rigid motion of the source changes, serves every iteration's
        weighted SVD (a second iteration only re-solves the same correspondences)."""
        cfg = self.config.tfmr
        training = self.training
        num_iters = _checked_iterations(num_iters, cfg.iters_train if training else cfg.iters_test)
        src_xyz, tgt_xyz = src[..., :3], tgt[..., :3]
        src_nbrs, tgt_nbrs = self._checked_neighbours(src_xyz, tgt_xyz, neighbours)
        unit = torch.is_grad_enabled()
        src_feats, src_local = self._invariant_features(src, src_nbrs, unit)
        tgt_feats, tgt_local = self._invariant_features(tgt, tgt_nbrs, unit)
        rot, trans = _centroid_offset(src_xyz, tgt_xyz)
        cg = self._context_guided(src_local, tgt_local, target_overlap, (rot, trans))
        transforms = [geometry.se3_from_rt(rot, trans)]
        if num_iters == 0:
            return cg.output(transforms, cg.top_idx)
        target = (
            _TargetFeatures(tgt_feats)
            if unit
            else _TargetFeatures(
                tgt_feats, _inverse_norms(tgt_feats), tgt_feats.transpose(1, 2).contiguous()
            )
        )
        similarity = _similarity_of(geometry.gather_points(src_feats, cg.top_idx), target)
        tgt_xyz = tgt_xyz.expand(src.shape[0], -1, -1)
        n2, k = self._matching_sizes(cg.top_idx.shape[1], tgt.shape[1])
        representative, weights, cols = _feature_matching_removal(similarity, cg.top_idx, n2, k)
        for _ in range(num_iters):
            with full_precision(src_xyz):
                moved_xyz = geometry.transform_points((rot, trans), src_xyz)
            rot, trans = _weighted_svd_update(
                moved_xyz, tgt_xyz, representative, weights, cols, cg.overlap_src, rot, trans
            )
            transforms.append(geometry.se3_from_rt(rot, trans))
        if not training:
            return cg.output(transforms, representative)
        return cg.output(transforms, representative, similarity, cg.top_idx)

    def _matching_sizes(self, n1: int, m: int) -> tuple[int, int]:
        """How many of the top-N1 ``n1`` source points the feature matching removal keeps and
        how many target points each is matched to (of ``m``), in this mode (train or test)."""
        cfg = self.config.tfmr
        top_prob = cfg.top_prob_train if self.training else cfg.top_prob_test
        top_k = cfg.top_k_train if self.training else cfg.top_k_test
        return max(1, round(top_prob * n1)), min(top_k, m)

    def _invariant_features(
        self, cloud: torch.Tensor, nbrs: torch.Tensor, unit: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The invariant transformer's features (B, N, blocks * C) of a cloud (B, N, 6) with
        its neighbour lists (B, N, k), and its PPF embedding's local features (B, N, C_p)."""
        xyz = cloud[..., :3]
        ppf = PPFEmbedding.point_pair_features(xyz, cloud[..., 3:], nbrs)
        return self.transformer(xyz, nbrs, ppf, unit=unit, local=True)

    def _context_guided(
        self,
        src_in: torch.Tensor,
        tgt_in: torch.Tensor,
        target_overlap: bool,
        start: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> _ContextGuided:
        """The CG module's T0 and overlap scores, and the source's top-N1 points by O_X.

        ``src_in`` (B, N, C) and ``tgt_in`` are the encoder's inputs (coordinates, or the
        invariant features); ``start``, R0 (B, 3, 3) and t0 (B, 3), replaces the T0 of an
        invariant CG module, which regresses none."""
        rot, trans, logits_src, logits_tgt = self.cg(src_in, tgt_in, target_overlap)
        if start is not None:
            rot, trans = start
        overlap_src = torch.softmax(logits_src, dim=-1)[..., 1]
        overlap_tgt = None if logits_tgt is None else torch.softmax(logits_tgt, dim=-1)[..., 1]
        n1 = min(self.config.tfmr.top_n1, src_in.shape[1])
        top_idx = overlap_src.detach().topk(n1, dim=1).indices
        return _ContextGuided(
            rot, trans, logits_src, logits_tgt, overlap_src, overlap_tgt, top_idx
        )

    def _checked_neighbours(
        self,
        src_xyz: torch.Tensor,
        tgt_xyz: torch.Tensor,
        neighbours: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The neighbour lists of both clouds, (B, N, k) and (B, M, k): computed, or the
        precomputed ones checked against the clouds' shapes (:class:`InputError`)."""
        if neighbours is None:
            return self.neighbours(src_xyz), self.neighbours(tgt_xyz)
        src_nbrs, tgt_nbrs = neighbours
        k = min(self.config.tfmr.num_neighbors, src_xyz.shape[1])
        if src_nbrs.shape != (*src_xyz.shape[:2], k) or tgt_nbrs.shape[:2] != tgt_xyz.shape[:2]:
            raise InputError(
                f'precomputed neighbours have shapes {tuple(src_nbrs.shape)} '
                f'and {tuple(tgt_nbrs.shape)}; expected (B, N, {k})'
            )
        return src_nbrs, tgt_nbrs

    def _target_features(
        self, tgt_xyz: torch.Tensor, tgt_nbrs: torch.Tensor, tgt_ppf: torch.Tensor
    ) -> _TargetFeatures:
        """The target's transformer features, computed once for every TFMR iteration.

        Without gradients the features stay in the compute dtype and the similarity is scaled
        by their inverse norms afterwards: cos = (f_x . f_y) / (|f_x| |f_y|), the same matrix
        up to rounding without the float32 copies and divisions of the whole (N, blocks * C)
        features (the forward pass about 8 % faster on a CPU in bf16; MODEL_CARD.md). Training
        keeps the unit features, numerically as before.
        """
        if torch.is_grad_enabled():
            return _TargetFeatures(self.transformer(tgt_xyz, tgt_nbrs, tgt_ppf))
        features = self.transformer(tgt_xyz, tgt_nbrs, tgt_ppf, unit=False)
        # Columns once for every iteration's product (the matmul would copy them each time).
        columns = features.transpose(1, 2).contiguous()
        return _TargetFeatures(features, _inverse_norms(features), columns)

    def _similarity(
        self,
        moved_xyz: torch.Tensor,
        src_nbrs: torch.Tensor,
        src_ppf: torch.Tensor,
        top_idx: torch.Tensor,
        target: _TargetFeatures,
    ) -> torch.Tensor:
        """Cosine similarity (B, N1, M) of the transformer features of the top-N1 points of the
        currently transformed source X' (B, N, 3) to every target point."""
        unit = target.inverse_norms is None
        src_feats = self.transformer(moved_xyz, src_nbrs, src_ppf, unit=unit)
        return _similarity_of(geometry.gather_points(src_feats, top_idx), target)


@dataclass(frozen=True)
class _ContextGuided:
    """What the CG module gives the TFMR iterations: T0 as R0 (B, 3, 3), t0 (B, 3), the
    overlap logits and scores, and top_idx (B, N1), the source's top-N1 points by O_X."""

    rot: torch.Tensor
    trans: torch.Tensor
    logits_src: torch.Tensor
    logits_tgt: torch.Tensor | None
    overlap_src: torch.Tensor
    overlap_tgt: torch.Tensor | None
    top_idx: torch.Tensor

    def output(
        self,
        transforms: list[torch.Tensor],
        representative: torch.Tensor,
        similarity: torch.Tensor | None = None,
        similarity_idx: torch.Tensor | None = None,
    ) -> ROPNetOutput:
        """The forward pass's result, ending with the last of ``transforms``."""
        return ROPNetOutput(
            T_target_source=transforms[-1],
            transforms=transforms,
            overlap_src=self.overlap_src,
            overlap_tgt=self.overlap_tgt,
            overlap_logits_src=self.logits_src,
            overlap_logits_tgt=self.logits_tgt,
            representative_idx=representative,
            similarity=similarity,
            similarity_idx=similarity_idx,
        )


@dataclass(frozen=True)
class _TargetFeatures:
    """The target's transformer features (1 or B, M, C): unit-length ones (with gradients),
    or unscaled ones with their inverse norms (B, M) and the (B, C, M) columns."""

    features: torch.Tensor
    inverse_norms: torch.Tensor | None = None
    columns: torch.Tensor | None = None


def _centroid_offset(
    src_xyz: torch.Tensor, tgt_xyz: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The invariant network's T0: no rotation, the offset of the centroids; R0 (B, 3, 3) and
    t0 (B, 3) float32 from src_xyz (B, N, 3) and tgt_xyz (B or 1, M, 3). It moves with the pair:
    in another world frame G it is G T0 G^-1."""
    batch = src_xyz.shape[0]
    with full_precision(src_xyz):
        rot = torch.eye(3, device=src_xyz.device).expand(batch, 3, 3)
        trans = tgt_xyz.float().mean(dim=1) - src_xyz.float().mean(dim=1)
    return rot, trans.expand(batch, 3)


def _checked_iterations(num_iters: int | None, default: int) -> int:
    """``num_iters``, or ``default`` when None; :class:`InputError` when negative."""
    if num_iters is None:
        num_iters = default
    if num_iters < 0:
        raise InputError(f'num_iters must be at least 0, got {num_iters}')
    return num_iters


def _similarity_of(src_feats: torch.Tensor, target: _TargetFeatures) -> torch.Tensor:
    """Cosine similarity (B, N1, M) of source features (B, N1, C) to the target's: unit
    features multiplied, or unscaled ones scaled by both inverse norms afterwards."""
    if target.inverse_norms is None:
        return src_feats @ target.features.transpose(1, 2)
    return (
        (src_feats @ target.columns)
        * _inverse_norms(src_feats)[..., None]
        * target.inverse_norms[:, None]
    )


def _feature_matching_removal(
    similarity: torch.Tensor, top_idx: torch.Tensor, n2: int, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keep the ``n2`` of the top-N1 source points with the best similarity, each with its
    ``k`` most similar target points.

    Args:
        similarity: (B, N1, M) of the top-N1 source points ``top_idx`` (B, N1).

    Returns:
        representative (B, n2) source indices, weights (B, n2, k) their similarities and
        cols (B, n2, k) the target indices.
    """
    best = similarity.detach().amax(dim=-1)
    keep = best.topk(n2, dim=1).indices
    representative = torch.gather(top_idx, 1, keep)
    weights, cols = geometry.gather_points(similarity, keep).topk(k, dim=-1)
    return representative, weights, cols


def _weighted_svd_update(
    moved_xyz: torch.Tensor,
    tgt_xyz: torch.Tensor,
    representative: torch.Tensor,
    weights: torch.Tensor,
    cols: torch.Tensor,
    overlap_src: torch.Tensor,
    rot: torch.Tensor,
    trans: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One TFMR step's pose: the representatives of X' (B, N, 3) matched to the weighted mean
    of their top-k target points (B, M, 3), weighted SVD with the overlap scores (B, N) as
    correspondence weights, composed with the current R (B, 3, 3), t (B, 3): ``R = R_i R``,
    ``t = R_i t + t_i``."""
    with full_precision(weights):
        weights = weights.float().clamp_min(1e-6)
        weights = weights / weights.sum(dim=-1, keepdim=True)
        matched = (geometry.gather_points(tgt_xyz, cols) * weights[..., None]).sum(dim=2)
        rot_i, trans_i = geometry.weighted_kabsch(
            geometry.gather_points(moved_xyz, representative),
            matched,
            torch.gather(overlap_src, 1, representative),
        )
        rot = rot_i @ rot
        trans = (rot_i @ trans[..., None])[..., 0] + trans_i
    return rot, trans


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
