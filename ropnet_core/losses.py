"""ROPNet's losses (Sec. 3.4, App. A): L_total = a L_fin + b L_ol + c L_init.

``L_fin`` and ``L_init`` are L1 distances between the source transformed by the predicted and by
the ground-truth rotation, plus the L1 translation error; ``L_ol`` is the cross-entropy of the
overlap scores against labels from the ground-truth alignment (threshold d). An optional dense
term supervises the similarity matrix (InfoNCE of each overlapping source point against its
ground-truth neighbour in the target); its weight defaults to 0, which is the paper's loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ropnet_core import geometry
from ropnet_core.config import LossConfig
from ropnet_core.errors import InputError
from ropnet_core.model import ROPNetOutput

__all__ = ['LossTerms', 'ROPNetLoss', 'transform_loss']


@dataclass
class LossTerms:
    """Scalar loss tensors of one batch; ``total`` is what gets back-propagated."""

    total: torch.Tensor
    fin: torch.Tensor
    init: torch.Tensor
    ol: torch.Tensor
    sim: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        """Detached values for logging."""
        return {
            name: float(getattr(self, name).detach())
            for name in ('total', 'fin', 'init', 'ol', 'sim')
        }


def transform_loss(
    T_pred: torch.Tensor, T_gt: torch.Tensor, src_xyz: torch.Tensor
) -> torch.Tensor:
    """``mean |X R^T - X R_gt^T| + mean |t - t_gt|`` (the paper's L_fin / L_init).

    Args:
        T_pred: (B, 4, 4) predicted source-to-target transform.
        T_gt: (B, 4, 4) ground truth.
        src_xyz: (B, N, 3) source points X.

    Returns:
        Scalar tensor.
    """
    rotated = src_xyz @ T_pred[:, :3, :3].transpose(1, 2)
    rotated_gt = src_xyz @ T_gt[:, :3, :3].transpose(1, 2)
    return F.l1_loss(rotated, rotated_gt) + F.l1_loss(T_pred[:, :3, 3], T_gt[:, :3, 3])


class ROPNetLoss(nn.Module):
    """Weighted sum of L_fin, L_ol, L_init and the optional dense similarity term."""

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()

    def _overlap_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        weight = torch.tensor([1.0, self.config.overlap_pos_weight], device=logits.device)
        return F.cross_entropy(
            logits.reshape(-1, 2).float(), labels.reshape(-1).long(), weight=weight
        )

    def _similarity_loss(
        self,
        output: ROPNetOutput,
        src_xyz: torch.Tensor,
        tgt_xyz: torch.Tensor,
        T_gt: torch.Tensor,
        overlap_src: torch.Tensor,
    ) -> torch.Tensor:
        """InfoNCE of the top-N1 rows of the similarity matrix against GT nearest neighbours."""
        if output.similarity is None or output.similarity_idx is None:
            return src_xyz.new_zeros(())
        rows = geometry.gather_points(src_xyz, output.similarity_idx)
        rows_in_tgt = geometry.transform_points(T_gt, rows)
        _, nearest = geometry.knn(rows_in_tgt, tgt_xyz, 1)
        positive = torch.gather(overlap_src, 1, output.similarity_idx).float()
        logits = output.similarity.float() / self.config.similarity_temperature
        per_row = F.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), nearest.reshape(-1), reduction='none'
        ).reshape(positive.shape)
        return (per_row * positive).sum() / positive.sum().clamp_min(1.0)

    def forward(self, output: ROPNetOutput, batch: dict[str, torch.Tensor]) -> LossTerms:
        """Loss of one batch.

        Args:
            output: the network's output.
            batch: ``src`` (B, N, 6), ``tgt`` (B, M, 6), ``T_gt`` (B, 4, 4),
                ``overlap_src`` (B, N) bool, ``overlap_tgt`` (B, M) bool.

        Returns:
            :class:`LossTerms`.
        """
        missing = {'src', 'tgt', 'T_gt', 'overlap_src', 'overlap_tgt'} - set(batch)
        if missing:
            raise InputError(f'batch lacks {sorted(missing)}')
        cfg = self.config
        src_xyz = batch['src'][..., :3].float()
        T_gt = batch['T_gt'].float()
        init = transform_loss(output.transforms[0], T_gt, src_xyz)
        if len(output.transforms) > 1:
            fin = torch.stack(
                [transform_loss(T, T_gt, src_xyz) for T in output.transforms[1:]]
            ).mean()
        else:  # the CG module alone (num_iters=0): there is no final transform to supervise
            fin = src_xyz.new_zeros(())
        ol = 0.5 * (
            self._overlap_loss(output.overlap_logits_src, batch['overlap_src'])
            + self._overlap_loss(output.overlap_logits_tgt, batch['overlap_tgt'])
        )
        if cfg.weight_similarity > 0:
            sim = self._similarity_loss(
                output, src_xyz, batch['tgt'][..., :3].float(), T_gt, batch['overlap_src']
            )
        else:
            sim = src_xyz.new_zeros(())
        total = (
            cfg.weight_fin * fin
            + cfg.weight_ol * ol
            + cfg.weight_init * init
            + cfg.weight_similarity * sim
        )
        return LossTerms(total=total, fin=fin, init=init, ol=ol, sim=sim)
