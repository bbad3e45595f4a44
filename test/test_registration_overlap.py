"""The Registrar's published overlap scores: the network's, sharpened by a valid alignment."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_scenes import SMALL_MODEL, partial_noisy_pair

from ropnet_core.data.pairs import overlap_labels
from ropnet_core.errors import InputError
from ropnet_core.metrics import overlap_roc_auc
from ropnet_core.model import ROPNet
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import config_from_dotted


@pytest.fixture(scope='module')
def untrained() -> ROPNet:
    torch.manual_seed(0)
    return ROPNet(SMALL_MODEL).eval()


@pytest.fixture(scope='module')
def cropped_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A procedural shape seen twice, each view 70 % of it beyond a random plane, with noise."""
    return partial_noisy_pair('chair', 3)


def auc(scores: np.ndarray, truth: np.ndarray) -> float:
    return overlap_roc_auc([scores], [truth]).pooled


def test_a_valid_alignment_makes_the_scores_predict_the_true_overlap(untrained, cropped_pair):
    source, target, T_gt = cropped_pair
    truth = overlap_labels(source[:, :3], target[:, :3], T_gt, 0.05)[0]
    assert 0.2 < truth.mean() < 0.9  # both classes are there
    result = Registrar(model=untrained).register(source, target, initial=T_gt)
    assert result.valid
    assert result.overlap_score.shape == result.network_overlap.shape == (len(source),)
    assert auc(result.overlap_score, truth) > 0.9
    assert auc(result.overlap_score, truth) > auc(result.network_overlap, truth) + 0.1
    assert 0.0 <= result.overlap_score.min() and result.overlap_score.max() <= 1.0


def test_an_invalid_registration_publishes_the_networks_scores(untrained, cropped_pair):
    source, target, T_gt = cropped_pair
    config = config_from_dotted({'validation.min_fitness': 1.0})
    result = Registrar(config, model=untrained).register(source, target, initial=T_gt)
    assert not result.valid
    np.testing.assert_array_equal(result.overlap_score, result.network_overlap)


def test_weight_zero_keeps_the_networks_scores(untrained, cropped_pair):
    source, target, T_gt = cropped_pair
    config = config_from_dotted({'overlap.aligned_weight': 0.0})
    result = Registrar(config, model=untrained).register(source, target, initial=T_gt)
    assert result.valid
    np.testing.assert_array_equal(result.overlap_score, result.network_overlap)


@pytest.mark.parametrize(
    'name, value', [('overlap.aligned_weight', 1.5), ('overlap.distance_voxels', 0.0)]
)
def test_bad_overlap_settings_are_refused(name, value):
    with pytest.raises(InputError, match=name.split('.')[1]):
        config_from_dotted({name: value})
