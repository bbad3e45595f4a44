"""The packaged default checkpoint loads without a path and still registers held-out pairs.

A broken checkpoint, a loader regression or an architecture change that no longer matches the
shipped weights fails here. The pairs come from families held out of training (unseen
categories), with the test-time protocol and noise.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ropnet_core.checkpoint import default_checkpoint_path, load_checkpoint, load_model
from ropnet_core.config import PairConfig
from ropnet_core.data.pairs import make_pair
from ropnet_core.data.procedural import HELD_OUT_FAMILIES, generate_shape
from ropnet_core.metrics import registration_errors
from ropnet_core.registration import Registrar

MEAN_ERROR_R_MAX_DEG = 12.0
"""Bound on the mean rotation error of the fixed pairs below, each in a random world frame
(network alone, 2 iterations); the packaged weights give 7.14 deg (one pair 27 deg) and
Error(t) 0.18, randomly initialised ones about 30 deg; eight pairs are too few to rank
checkpoints (the model card's 448 pairs do)."""
MEAN_ERROR_T_MAX = 0.3

REFINED_MEDIAN_ERROR_R_MAX_DEG = 1.0
"""Bound on the median rotation error of the same pairs through the default ``Registrar``
(network + refinement); the packaged weights give 0.16-1.58 deg on all eight pairs (median
0.41 deg, torch's lower median)."""


def held_out_pairs(count: int = 8, random_frame: bool = True) -> dict[str, torch.Tensor]:
    """Held-out pairs of the paper's protocol, each in its own random world frame."""
    pairs = []
    config = PairConfig(random_frame=random_frame)
    for i in range(count):
        family = HELD_OUT_FAMILIES[i % len(HELD_OUT_FAMILIES)]
        points, normals = generate_shape(family, 1000 + i)
        pairs.append(make_pair(points, normals, config, np.random.default_rng(i), train=False))
    return {
        key: torch.from_numpy(np.stack([getattr(p, key) for p in pairs]))
        for key in ('src', 'tgt', 'T_gt')
    }


def test_packaged_checkpoint_is_installed_small_and_fp16() -> None:
    path = default_checkpoint_path()
    assert path.is_file(), f'no default checkpoint at {path}'
    assert path.stat().st_size <= 15 * 1024 * 1024
    assert (path.parent / 'MODEL_CARD.md').is_file()
    _, _, extra = load_checkpoint(path)
    assert extra.get('kind') == 'ropnet-weights'


def test_packaged_checkpoint_registers_held_out_pairs() -> None:
    model = load_model()  # no path: the packaged default
    batch = held_out_pairs()
    with torch.inference_mode():
        T_pred = model(batch['src'], batch['tgt']).T_target_source
    errors = registration_errors(T_pred.double(), batch['T_gt'].double())
    assert float(errors.error_r_deg.mean()) < MEAN_ERROR_R_MAX_DEG, errors.error_r_deg
    assert float(errors.error_t.mean()) < MEAN_ERROR_T_MAX, errors.error_t


def test_packaged_network_gives_the_same_motion_in_every_world_frame() -> None:
    model = load_model()
    framed, upright = held_out_pairs(4), held_out_pairs(4, random_frame=False)
    with torch.inference_mode():
        errors = [
            registration_errors(
                model(b['src'], b['tgt']).T_target_source.double(), b['T_gt'].double()
            ).error_r_deg
            for b in (framed, upright)
        ]
    # The same pairs in another frame: the same error, up to float32 rounding in the frame.
    torch.testing.assert_close(errors[0], errors[1], atol=0.05, rtol=0.0)


@pytest.mark.slow
def test_default_registrar_refines_held_out_pairs_below_a_degree() -> None:
    registrar = Registrar()  # the packaged checkpoint and the default refinement
    batch = held_out_pairs()
    T_pred = np.stack(
        [
            registrar.register(
                src.numpy().astype(np.float64), tgt.numpy().astype(np.float64)
            ).T_target_source
            for src, tgt in zip(batch['src'], batch['tgt'])
        ]
    )
    errors = registration_errors(torch.from_numpy(T_pred), batch['T_gt'].double())
    assert float(errors.error_r_deg.median()) < REFINED_MEDIAN_ERROR_R_MAX_DEG, errors.error_r_deg
    assert int((errors.error_r_deg < 2.0).sum()) >= 6, errors.error_r_deg
