"""Stand-ins and shared rules for the tests of ``ropnet_core.registration``.

Networks that return preset or otherwise computed normalised transforms (so no trained
checkpoint is needed), the registrar configs those tests isolate one stage with, unit changes of
transforms and readers of a registration's trace. Imported as a plain module, like
``icp_double``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from synthetic_scenes import corridor, plane, sphere
from torch import nn

from ropnet_core.model import ROPNetOutput
from ropnet_core.refine import point_to_plane_icp
from ropnet_core.registration import PreparedCloud, Registrar, Registration, StageTrace
from ropnet_core.registration.config import config_from_dotted
from ropnet_core.registration.quality import QualityModel

# The fallback stages' own rules, isolated from the other starts of ``refine.all_starts``.
ONE_START = config_from_dotted({'refine.all_starts': False})


NO_STARTS = config_from_dotted(
    {
        'refine.all_starts': False,
        'starts.count': 0,
        'starts.turn_candidates': 0,
        'features.enabled': False,
        'starts.tight_corr_voxels': 0.0,
        'network_turns.count': 0,
    }
)
"""ICP from the first estimate only: neither near nor far extra starts, nor the tight-gate ICP,
nor the network on turned copies, nor features."""

STARTS_ONLY = config_from_dotted(
    {
        'refine.all_starts': False,
        'features.enabled': False,
        'starts.tight_corr_voxels': 0.0,
        'network_turns.count': 0,
    }
)
"""The near and far extra starts, without the tight-gate ICP, the network on turned copies and
the feature candidate."""


DEGENERATE = {'plane': plane, 'corridor': corridor, 'sphere': sphere}
DEGENERACY_CONFIG = {'preparation.num_points': 256, 'preparation.max_dense_points': 2000}
"""Scenes whose surfaces leave a motion free, by name, and the sizes they are registered at."""


def network_output(T: np.ndarray, n: int, m: int, overlap: float = 0.75) -> ROPNetOutput:
    T_t = torch.as_tensor(T, dtype=torch.float32)[None]
    return ROPNetOutput(
        T_target_source=T_t,
        transforms=[T_t],
        overlap_src=torch.full((1, n), overlap),
        overlap_tgt=torch.full((1, m), overlap),
        overlap_logits_src=torch.zeros(1, n, 2),
        overlap_logits_tgt=torch.zeros(1, m, 2),
        representative_idx=torch.arange(10)[None],
    )


class FixedNetwork(nn.Module):
    """Returns one preset normalised transform and overlap score for every pair."""

    def __init__(self, T: np.ndarray, overlap: float = 0.75) -> None:
        super().__init__()
        self.T = T
        self.overlap = overlap
        self.inputs: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, src, tgt, num_iters=None, target_overlap=True) -> ROPNetOutput:
        self.inputs.append((src.clone(), tgt.clone()))
        return network_output(self.T, src.shape[1], tgt.shape[1], self.overlap)


class IcpNetwork(nn.Module):
    """Stands in for a trained network: estimates the motion in the normalised frame by
    point-to-plane ICP from identity between the two network samples of every pair of the
    batch (a target batch of one is shared by every source, as in ROPNet)."""

    def forward(self, src, tgt, num_iters=None, target_overlap=True) -> ROPNetOutput:
        estimates = []
        targets = tgt.expand(len(src), -1, -1)
        for s, t in zip(src.double().numpy(), targets.double().numpy()):
            estimates.append(
                point_to_plane_icp(
                    s[:, :3],
                    t[:, :3],
                    t[:, 3:],
                    np.eye(4),
                    max_corr_dist=0.3,
                    fitness_dist=0.05,
                    max_iters=40,
                    rotation_tol_rad=1e-6,
                ).T_target_source
            )
        out = network_output(estimates[0], src.shape[1], tgt.shape[1])
        return dataclasses.replace(
            out, T_target_source=torch.as_tensor(np.stack(estimates), dtype=torch.float32)
        )


def to_units(T: np.ndarray, scale: float, offset: np.ndarray) -> np.ndarray:
    """``A T A^-1`` with ``A x = scale x + offset``: T acting on the scaled, shifted clouds."""
    A = np.diag([scale, scale, scale, 1.0])
    A[:3, 3] = offset
    return A @ T @ np.linalg.inv(A)


def from_units(T: np.ndarray, scale: float, offset: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_units`; errors are then measured near the clouds, in metres."""
    return to_units(T, 1.0 / scale, -np.asarray(offset) / scale)


def network_at(
    registrar: Registrar, source: PreparedCloud, target: PreparedCloud, T: np.ndarray
) -> FixedNetwork:
    """A network whose estimate, brought back to metres by ``registrar``, is ``T``."""
    _, _, centre, scale = registrar.network.pair_input(source, target)
    return FixedNetwork(to_units(T, scale, -scale * centre))


def stage(registration: Registration, name: str) -> StageTrace:
    """The trace of one stage of ``registration``."""
    (found,) = [s for s in registration.trace if s.name == name]
    return found


def candidate_kinds(registration: Registration) -> list[str]:
    """The kinds of every candidate after the first refinement, in order."""
    return [c.kind for s in registration.trace if s.name != 'refine' for c in s.candidates]


def constant_quality(logit: float) -> QualityModel:
    """A quality model that gives every registration ``sigmoid(logit)``."""
    return QualityModel(('fitness',), np.zeros(1), np.ones(1), np.zeros(1), logit, 0.5, {})
