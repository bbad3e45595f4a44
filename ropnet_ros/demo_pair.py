"""``ropnet-demo``'s pair mode: one procedural sample pair (the paper's test-time protocol)
registered by the network alone, with the paper's errors."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

    from ropnet_core.data.pairs import Pair
    from ropnet_core.metrics import RegistrationErrors
    from ropnet_core.model import ROPNet, ROPNetOutput

__all__ = ['DEFAULT_FAMILY', 'PairDemo', 'format_pair', 'pair_demo']

DEFAULT_FAMILY = 'airplane'
"""Shape family of the ``--pair`` sample (not symmetric, seen in training)."""


@dataclass(frozen=True)
class PairDemo:
    """What :func:`pair_demo` did.

    Attributes:
        family: shape family of the sample.
        seed: seed of the shape and of the pair.
        num_source: source points (N, after the crop).
        num_target: target points (M).
        T_pred: (4, 4) float64 the network's ``T_target_source`` (unit-sphere units).
        T_gt: (4, 4) float64 the ground truth.
        error_r_deg: Error(R), the isotropic rotation error (deg).
        error_t: Error(t), the isotropic translation error (unit-sphere units).
        mae_r_deg: MAE(R) (deg).
        mae_t: MAE(t).
        seconds: duration of the forward pass (s).
        random_frame: whether the pair was put in a random world frame.
        overlap_auc: ROC AUC of the network's source overlap scores against the true overlap.
        figure: the PNG of the aligned pair coloured by overlap score, when one was written.
    """

    family: str
    seed: int
    num_source: int
    num_target: int
    T_pred: np.ndarray
    T_gt: np.ndarray
    error_r_deg: float
    error_t: float
    mae_r_deg: float
    mae_t: float
    seconds: float
    random_frame: bool = False
    overlap_auc: float = float('nan')
    figure: Path | None = None


def pair_demo(
    checkpoint: str | Path,
    *,
    family: str = DEFAULT_FAMILY,
    seed: int = 0,
    device: str = 'cpu',
    random_frame: bool = False,
    figure: str | Path | None = None,
) -> PairDemo:
    """Register one procedural sample pair (paper test-time protocol) with the network alone.

    Args:
        checkpoint: ROPNet checkpoint.
        family: procedural shape family (:func:`ropnet_core.data.procedural.family_names`).
        seed: seeds the shape and the pair (crop, transform, noise).
        device: torch device.
        random_frame: put the pair in a random world frame (the random-frame protocol).
        figure: write a PNG of the pair aligned by the network, the source coloured by its
            overlap score beside the true overlap (:func:`ropnet_core.plots.overlap_figure`).

    Raises:
        CheckpointError: the checkpoint cannot be loaded.
        InputError: unknown family or a bad device.
    """
    from ropnet_core.checkpoint import load_model
    from ropnet_core.plots import overlap_figure

    model = load_model(checkpoint, device=device)
    pair = _sample_pair(family, seed, random_frame)
    out, seconds = _timed_forward(model, pair)
    T_pred, T_gt, errors, scores, auc = _scored(out, pair)
    if figure is not None:
        figure = overlap_figure(
            pair.src[:, :3],
            pair.tgt[:, :3],
            T_pred.numpy(),
            scores,
            truth=pair.overlap_src,
            path=figure,
            title=f'{family}, seed {seed}: Error(R) {float(errors.error_r_deg[0]):.2f} deg, '
            f'overlap AUC {auc:.2f}',
        )
    return PairDemo(
        family=family,
        seed=seed,
        num_source=len(pair.src),
        num_target=len(pair.tgt),
        T_pred=T_pred.numpy(),
        T_gt=T_gt.numpy(),
        error_r_deg=float(errors.error_r_deg[0]),
        error_t=float(errors.error_t[0]),
        mae_r_deg=float(errors.mae_r_deg[0]),
        mae_t=float(errors.mae_t[0]),
        seconds=seconds,
        random_frame=random_frame,
        overlap_auc=float(auc),
        figure=None if figure is None else Path(figure),
    )


def _sample_pair(family: str, seed: int, random_frame: bool) -> Pair:
    """The procedural ``family`` shape of ``seed`` made into a test-time pair."""
    from ropnet_core.config import PairConfig
    from ropnet_core.data.pairs import make_pair
    from ropnet_core.data.procedural import generate_shape

    points, normals = generate_shape(family, seed)
    config = PairConfig(random_frame=random_frame)
    return make_pair(points, normals, config, np.random.default_rng([seed, 1]), train=False)


def _timed_forward(model: ROPNet, pair: Pair) -> tuple[ROPNetOutput, float]:
    """The network's output on ``pair`` (a batch of one on the model's device) and the
    duration of its forward pass (s)."""
    import torch

    target_device = next(model.parameters()).device
    src = torch.from_numpy(pair.src)[None].to(target_device)
    tgt = torch.from_numpy(pair.tgt)[None].to(target_device)
    start = time.perf_counter()
    with torch.inference_mode():
        out = model(src, tgt)
    return out, time.perf_counter() - start


def _scored(
    out: ROPNetOutput, pair: Pair
) -> tuple[torch.Tensor, torch.Tensor, RegistrationErrors, np.ndarray, float]:
    """T_pred and T_gt ((4, 4) float64 on the CPU), the paper's errors, the source overlap
    scores (N,) and their pooled ROC AUC against the true overlap."""
    import torch

    from ropnet_core.metrics import overlap_roc_auc, registration_errors

    T_pred = out.T_target_source[0].double().cpu()
    T_gt = torch.from_numpy(pair.T_gt).double()
    errors = registration_errors(T_pred[None], T_gt[None])
    scores = out.overlap_src[0].float().cpu().numpy()
    auc = overlap_roc_auc(scores[None], pair.overlap_src[None]).pooled
    return T_pred, T_gt, errors, scores, auc


def _matrix_lines(T: np.ndarray) -> list[str]:
    return ['  [' + ' '.join(f'{value:+.4f}' for value in row) + ']' for row in T]


def _euler_xyz_deg(T: np.ndarray) -> str:
    from scipy.spatial.transform import Rotation

    angles = Rotation.from_matrix(T[:3, :3]).as_euler('xyz', degrees=True)
    return ', '.join(f'{a:+.2f}' for a in angles)


def format_pair(demo: PairDemo) -> str:
    """The transforms and the errors of a :class:`PairDemo`, as printed."""
    header = (
        f'sample pair: procedural {demo.family!r}, seed {demo.seed}, {demo.num_source} '
        f'source and {demo.num_target} target points (unit sphere, paper test protocol '
        f'with noise{", in a random world frame" if demo.random_frame else ""})'
    )
    lines = [
        header,
        'recovered T_target_source (network only):',
        *_matrix_lines(demo.T_pred),
        'ground truth T_target_source:',
        *_matrix_lines(demo.T_gt),
    ]
    for name, T in (('recovered', demo.T_pred), ('ground truth', demo.T_gt)):
        lines.append(
            f'{name:>12}: euler xyz ({_euler_xyz_deg(T)}) deg, translation '
            f'({", ".join(f"{v:+.4f}" for v in T[:3, 3])})'
        )
    lines.append(
        f'Error(R) {demo.error_r_deg:.3f} deg, Error(t) {demo.error_t:.5f}, '
        f'MAE(R) {demo.mae_r_deg:.3f} deg, MAE(t) {demo.mae_t:.5f} '
        f'({demo.seconds * 1e3:.0f} ms)'
    )
    lines.append(f'overlap score ROC AUC {demo.overlap_auc:.3f} (0.5 = chance)')
    if demo.figure is not None:
        lines.append(f'figure: {demo.figure}')
    return '\n'.join(lines)
