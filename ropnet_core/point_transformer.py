"""The TFMR module's features (Sec. 3.3, App. A): the PPF embedding
``max_k mu([m_i, m_i - x, PPF_i])`` over the k nearest neighbours within a radius, then
offset-attention blocks with Group Normalisation whose outputs are concatenated and
L2-normalised."""

from __future__ import annotations

from itertools import pairwise

import torch
import torch.nn.functional as F
from torch import nn

from ropnet_core import geometry
from ropnet_core.config import TFMRConfig
from ropnet_core.layers import ChannelsFirstLinear, full_precision

__all__ = ['OffsetAttention', 'PPFEmbedding', 'PointTransformer']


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

    ``invariant`` drops the coordinate terms: ``max_k mu(PPF_i)``, a rotation-invariant feature
    whose first layer reads the 4 PPF channels alone.
    """

    def __init__(self, config: TFMRConfig, invariant: bool = False) -> None:
        super().__init__()
        self.config = config
        self.invariant = invariant
        channels = config.local_channels
        self.first = nn.Linear(4 if invariant else 10, channels[0])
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
        with full_precision(xyz), torch.no_grad():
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
        if self.invariant:
            return self._invariant(ppf)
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
        return self._rows_rest(h)

    def _rows_rest(self, h: torch.Tensor) -> torch.Tensor:
        """The inference layout from the first layer's output (B, k, N, C) on: its norm and
        ReLU, the rest of the MLP, the max over the neighbours -> (B, C_p, N)."""
        h = F.relu(self._norm_rows(self.first_norm, h), inplace=True)
        for layer in self.rest:
            if isinstance(layer, nn.GroupNorm):
                h = self._norm_rows(layer, h)
            elif isinstance(layer, nn.Linear):
                h = F.linear(h, layer.weight, layer.bias)
            else:
                h = layer(h)
        return h.amax(dim=1).transpose(1, 2)  # max()'s values, faster without the indices

    def _invariant(self, ppf: torch.Tensor) -> torch.Tensor:
        """``max_k mu(PPF_i)`` of ppf (B, k, N, 4) -> (B, C_p, N), in either layout."""
        ppf = ppf.to(self.first.weight.dtype)
        if not torch.is_grad_enabled():
            return self._rows_rest(F.linear(ppf, self.first.weight, self.first.bias))
        batch, k, n, _ = ppf.shape
        flat = ppf.permute(0, 3, 1, 2).reshape(batch, 4, k * n)
        h = torch.matmul(self.first.weight, flat) + self.first.bias[:, None]
        h = F.relu(self.first_norm(h), inplace=True)
        h = self.rest(h)
        return h.view(batch, h.shape[1], k, n).max(dim=2).values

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

    def __init__(self, config: TFMRConfig, invariant: bool = False) -> None:
        super().__init__()
        self.embedding = PPFEmbedding(config, invariant)
        c_in = config.local_channels[-1]
        c = config.attention_channels
        self.input_proj = nn.Identity() if c_in == c else ChannelsFirstLinear(c_in, c)
        self.blocks = nn.ModuleList(
            OffsetAttention(c, max(1, c // config.qk_reduction), config.group_norm_groups)
            for _ in range(config.num_attention_blocks)
        )

    def forward(
        self,
        xyz: torch.Tensor,
        nbr_idx: torch.Tensor,
        ppf: torch.Tensor,
        unit: bool = True,
        local: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Per-point features of one cloud.

        Args:
            xyz: (B, N, 3) points in the current frame (unused by the invariant embedding).
            nbr_idx: (B, N, k) neighbour indices.
            ppf: (B, k, N, 4) point pair features (:meth:`PPFEmbedding.point_pair_features`).
            unit: L2-normalise the features in float32; False returns the blocks' outputs as
                they are, in the compute dtype (bf16 under autocast).
            local: also return the PPF embedding's local features (B, N, C_p), e.g. for the
                invariant CG module.

        Returns:
            (B, N, blocks * C) features, contiguous; unit-length float32 when ``unit``; with
            ``local``, the pair (features, local features).
        """
        embedded = self.embedding(xyz, nbr_idx, ppf)
        x = self.input_proj(embedded)
        outputs = []
        for block in self.blocks:
            x = block(x)
            outputs.append(x)
        # Point-major: the concatenation writes the transposed blocks, the norm reduces the
        # innermost dimension and the feature matching gathers whole rows (normalising the
        # channels-first layout over its strided dimension cost twice as much on a CPU).
        features = torch.cat([x.transpose(1, 2) for x in outputs], dim=2)
        if unit:
            features = F.normalize(features.float(), dim=-1)
        return (features, embedded.transpose(1, 2)) if local else features
