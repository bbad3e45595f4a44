"""Network stage: ROPNet on a prepared pair under one similarity, its transform back in metres.

Both network samples are normalised by ONE similarity into the unit sphere the network was
trained in (:func:`pair_similarity`), and its estimate is brought back exactly
(``T = S^-1 T_n S``, :func:`similarity_to_metric`). :meth:`Network.turn_estimates` runs it on
copies of the source turned about its centroid, all in one batch against the one target.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ropnet_core.checkpoint import load_model
from ropnet_core.model import ROPNet, ROPNetOutput, bf16_inference_copy, compile_network
from ropnet_core.preprocess import PreparedCloud, pair_similarity, similarity_to_metric
from ropnet_core.refine import perturbed_starts
from ropnet_core.registration.config import NetworkConfig
from ropnet_core.registration.rigid import RIGID_TOL, project_to_rotation, rigidity_error

__all__ = ['Network', 'NetworkEstimate', 'native_bf16']


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bf16 matmuls natively (faster than fp32).

    CUDA: ``torch.cuda.is_bf16_supported()``. CPU: AVX512-BF16 or AMX tiles, as torch's CPU
    feature probes report them; False when the probes are unavailable.
    """
    if device.type == 'cuda':
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != 'cpu':
        return False
    probes = [
        getattr(torch.cpu, name, None)
        for name in ('_is_avx512_bf16_supported', '_is_amx_tile_supported')
    ]
    return any(bool(probe()) for probe in probes if callable(probe))


@dataclass(frozen=True)
class NetworkEstimate:
    """The network's answer for one pair.

    Attributes:
        T_coarse: (4, 4) float64 estimate of ``T_target_source`` (m), as the network gave it.
        T: ``T_coarse`` projected onto the rotations, or None when it is not a rigid motion.
        overlap: (K,) float32 overlap score of every network sample point of the source, in
            [0, 1] (non-finite scores set to 0).
        overlap_finite: whether every overlap score the network returned was finite.
        representative: (R,) int64 indices into the source sample of the points FMR kept.
    """

    T_coarse: np.ndarray
    T: np.ndarray | None
    overlap: np.ndarray
    overlap_finite: bool
    representative: np.ndarray


class Network:
    """ROPNet as the registrar runs it.

    Args:
        config: the network section.
        model: the network (moved to the device, eval mode; under bf16 a copy with bf16 linear
            weights, :func:`bf16_inference_copy`; compiled with ``config.compile``); None loads
            ``config.checkpoint`` (or the packaged default).

    Raises:
        CheckpointError: ``model`` is None and the checkpoint is missing or does not match.
    """

    def __init__(self, config: NetworkConfig, model: ROPNet | None = None) -> None:
        self.config = config
        self.device = torch.device(config.device)
        if model is None:
            model = load_model(config.checkpoint, device=self.device)
        self.bf16 = native_bf16(self.device) if config.bf16 is None else config.bf16
        """Whether the network runs under bf16 autocast (``config.bf16`` resolved)."""
        model = model.to(self.device).eval()
        self.model = bf16_inference_copy(model) if self.bf16 else model
        """The network run; under bf16 a copy with bf16 linear weights."""
        self.compiled = config.compile and compile_network(self.model, self.device)
        """Whether the network was compiled (``config.compile`` and a compiler available)."""

    def forward(self, src: torch.Tensor, tgt: torch.Tensor) -> ROPNetOutput:
        """The network on (B, K, 6) normalised clouds (a target batch of 1 is shared):
        inference mode, bf16 autocast as configured, no target overlap."""
        with (
            torch.inference_mode(),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16),
        ):
            return self.model(src, tgt, num_iters=self.config.num_iters, target_overlap=False)

    def warm_up(self, num_points: int, seed: int) -> float:
        """One pass on a random pair of ``num_points`` points, so that a compiled network
        compiles now. Returns the seconds it took."""
        rng = np.random.default_rng(seed)
        pair = []
        for _ in range(2):
            points = rng.normal(size=(num_points, 3))
            points /= np.linalg.norm(points, axis=1).max()
            normals = rng.normal(size=points.shape)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            cloud = np.concatenate([points, normals], axis=1).astype(np.float32)
            pair.append(torch.from_numpy(cloud)[None].to(self.device))
        start = time.perf_counter()
        self.forward(pair[0], pair[1])
        return time.perf_counter() - start

    def pair_input(
        self, source: PreparedCloud, target: PreparedCloud
    ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, float]:
        """The pair as the network sees it: both samples under one similarity.

        Returns:
            ``(src (1, K, 6), tgt (1, K', 6))`` float32 tensors on the device, and the
            similarity's ``centre`` (3,) (m) and ``scale`` (1/m).
        """
        src, tgt = source.sample, target.sample  # (K, 6) each, gathered once
        centre, scale = pair_similarity(src[:, :3], tgt[:, :3])

        def normalised(sample: np.ndarray) -> torch.Tensor:
            sample[:, :3] = (sample[:, :3] - centre) * scale
            return torch.from_numpy(sample.astype(np.float32))[None].to(self.device)

        return normalised(src), normalised(tgt), centre, scale

    def estimate(self, source: PreparedCloud, target: PreparedCloud) -> NetworkEstimate:
        """The network's estimate for the pair, in metres."""
        src, tgt, centre, scale = self.pair_input(source, target)
        out = self.forward(src, tgt)
        T_coarse = similarity_to_metric(
            out.T_target_source[0].double().cpu().numpy(), centre, scale
        )
        overlap = out.overlap_src[0].float().cpu().numpy()
        return NetworkEstimate(
            T_coarse=T_coarse,
            T=project_to_rotation(T_coarse) if rigidity_error(T_coarse) <= RIGID_TOL else None,
            overlap=np.clip(np.nan_to_num(overlap, nan=0.0), 0.0, 1.0).astype(np.float32),
            overlap_finite=bool(np.isfinite(overlap).all()),
            representative=out.representative_idx[0].cpu().numpy().astype(np.int64),
        )

    def turn_estimates(
        self, source: PreparedCloud, target: PreparedCloud, count: int, angle_deg: float
    ) -> np.ndarray:
        """The network's estimates from ``count`` copies of the source sample, each turned by
        ``angle_deg`` about its centroid (the axes of :func:`perturbed_starts`), in one batch.

        Returns:
            (H, 4, 4) rigid estimates of ``T_target_source`` (m), the turn undone; H may be
            less than ``count`` (a non-rigid estimate is dropped).
        """
        src, tgt, centre, scale = self.pair_input(source, target)
        sample = src[0].double().cpu().numpy()
        turns = perturbed_starts(
            np.eye(4), sample[:, :3].mean(axis=0), count, np.deg2rad(angle_deg)
        )[1:]  # (H, 4, 4)
        rotations = turns[:, :3, :3]
        turned = np.concatenate(
            [
                sample[None, :, :3] @ rotations.transpose(0, 2, 1) + turns[:, None, :3, 3],
                sample[None, :, 3:] @ rotations.transpose(0, 2, 1),
            ],
            axis=2,
        )
        # One target for every copy: encoded and run through the transformer once.
        out = self.forward(torch.from_numpy(turned.astype(np.float32)).to(self.device), tgt)
        estimates = []
        for T_turned, turn in zip(out.T_target_source.double().cpu().numpy(), turns):
            T = similarity_to_metric(T_turned @ turn, centre, scale)
            if rigidity_error(T) <= RIGID_TOL:
                estimates.append(project_to_rotation(T))
        return np.array(estimates).reshape(-1, 4, 4)
