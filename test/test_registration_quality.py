"""Registration.quality: the calibrated probability that a registration is within tolerance."""

from __future__ import annotations

import json

import numpy as np
import pytest
from icp_double import make_transform as transform
from registrar_doubles import FixedNetwork, constant_quality
from synthetic_scenes import room

from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.registration import Registrar
from ropnet_core.registration.config import ValidationConfig, config_from_dotted
from ropnet_core.registration.quality import (
    FEATURES,
    default_quality_path,
    fit_logistic,
    load_quality_model,
    translation_tolerance,
    within_tolerance,
)
from ropnet_core.registration.validation import invalid_reason

# Nothing but the network's estimate and its own ICP: a wrong estimate stays wrong.
GATED = {'validation.min_quality': load_quality_model().threshold}  # 99 % precision
NO_FALLBACKS = {
    'refine.all_starts': False,
    'starts.count': 0,
    'starts.turn_candidates': 0,
    'starts.tight_corr_voxels': 0.0,
    'features.enabled': False,
    'network_turns.count': 0,
}


@pytest.fixture(scope='module')
def room_pair():
    """Two independent scans of one room, the source from a moved sensor; T_target_source."""
    T_gt = transform((2.0, -3.0, 8.0), (0.3, -0.2, 0.1))
    target = room(20000, seed=1)
    source = (room(20000, seed=2) - T_gt[:3, 3]) @ T_gt[:3, :3]
    return source, target, T_gt


def network_giving(registrar: Registrar, source, target, T: np.ndarray) -> FixedNetwork:
    """A network that returns ``T`` (m) for this pair, in its own normalised frame."""
    src, tgt = registrar.prepare(source), registrar.prepare(target)
    _, _, centre, s = registrar.network.pair_input(src, tgt)
    S = np.diag([s, s, s, 1.0])
    S[:3, 3] = -s * centre
    return FixedNetwork(S @ T @ np.linalg.inv(S))


def test_the_packaged_model_loads_with_every_feature_known():
    model = load_quality_model()
    assert default_quality_path().is_file()
    assert set(model.features) <= set(FEATURES)
    assert 0.0 <= model.threshold <= 1.0
    assert np.all(model.scale > 0)
    X = np.random.default_rng(0).normal(size=(64, len(FEATURES))) * 10
    q = model.probabilities(X)
    assert q.shape == (64,)
    assert np.all((q >= 0) & (q <= 1))


ONE_FEATURE = {
    'features': ['fitness'],
    'mean': [0.5],
    'scale': [0.2],
    'coef': [3.0],
    'intercept': 0.0,
    'threshold': 0.5,
}


@pytest.mark.parametrize(
    ('text', 'message'),
    [
        ('{', 'cannot read the quality model'),
        (json.dumps({'features': ['fitness']}), 'not a quality model'),
        (json.dumps({**ONE_FEATURE, 'features': ['colour']}), 'bad features'),
        (json.dumps({**ONE_FEATURE, 'coef': [float('nan')]}), 'must be 1 numbers'),
        (json.dumps({**ONE_FEATURE, 'scale': [0.0]}), 'scales positive'),
        (json.dumps({**ONE_FEATURE, 'threshold': 2}), 'threshold must be in'),
    ],
)
def test_a_bad_quality_model_is_a_checkpoint_error(tmp_path, text, message):
    path = tmp_path / 'quality.json'
    path.write_text(text)
    with pytest.raises(CheckpointError, match=message):
        load_quality_model(path)
    config = config_from_dotted({'validation.quality_model': str(path)})
    with pytest.raises(CheckpointError, match=message):
        Registrar(config, model=FixedNetwork(np.eye(4)))


def test_a_missing_quality_model_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match='cannot read'):
        load_quality_model(tmp_path / 'absent.json')


def test_the_model_round_trips_through_json(tmp_path):
    model = load_quality_model()
    path = tmp_path / 'quality.json'
    path.write_text(json.dumps(model.to_dict()))
    again = load_quality_model(path)
    X = np.random.default_rng(1).uniform(size=(16, len(FEATURES)))
    np.testing.assert_allclose(again.probabilities(X), model.probabilities(X))


@pytest.mark.parametrize('value', [-0.1, 1.5, float('nan'), 'high'])
def test_min_quality_is_checked(value):
    with pytest.raises(InputError, match='ValidationConfig.min_quality'):
        ValidationConfig(min_quality=value)


def test_the_reason_names_quality_only_after_the_hard_checks():
    config = ValidationConfig()
    common = {'overlap_finite': True, 'condition_ratio': 0.5, 'fitness_dist_m': 0.01}
    reason = invalid_reason(config, fitness=0.8, quality=0.42, min_quality=0.9, **common)
    assert reason == 'quality 0.420 < validation.min_quality 0.9'
    assert invalid_reason(config, fitness=0.8, quality=0.95, min_quality=0.9, **common) == ''
    low_fitness = invalid_reason(config, fitness=0.1, quality=0.0, min_quality=0.9, **common)
    assert low_fitness.startswith('fitness 0.100 < min_fitness')
    degenerate = invalid_reason(
        config, fitness=0.8, quality=0.0, min_quality=0.9, **{**common, 'condition_ratio': 1e-4}
    )
    assert degenerate.startswith('degenerate geometry')


def test_tolerance_is_two_percent_of_the_extent_capped_at_five_centimetres():
    assert translation_tolerance(1.0) == pytest.approx(0.02)
    assert translation_tolerance(100.0) == pytest.approx(0.05)
    T_gt = transform((5.0, 0.0, 0.0), (0.1, 0.2, 0.3))
    assert within_tolerance(T_gt, T_gt, 1.0)
    assert within_tolerance(transform((0, 0, 0), (0.015, 0, 0)) @ T_gt, T_gt, 1.0)
    assert not within_tolerance(transform((0, 0, 0), (0.03, 0, 0)) @ T_gt, T_gt, 1.0)
    assert not within_tolerance(transform((0, 0, 0), (0.06, 0, 0)) @ T_gt, T_gt, 100.0)
    assert not within_tolerance(transform((0, 0, 2.5), (0, 0, 0)) @ T_gt, T_gt, 100.0)


def test_logistic_fit_separates_a_noisy_threshold():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 2))
    y = (x[:, 0] + 0.3 * rng.normal(size=400)) > 0
    coef, intercept = fit_logistic(x, y, l2=1.0)
    assert coef[0] > 2.0
    assert abs(coef[1]) < 0.5
    assert abs(intercept) < 0.5


def test_a_correct_registration_has_a_high_quality(room_pair):
    source, target, T_gt = room_pair
    probe = Registrar(model=FixedNetwork(np.eye(4)))
    gated = config_from_dotted(GATED)
    registrar = Registrar(gated, model=network_giving(probe, source, target, T_gt))
    registration = registrar.register(source, target)
    assert within_tolerance(registration.T_target_source, T_gt, 10.0)
    # A clean room is unlike every tuning pair: high, but not always above the threshold
    # chosen for 99 % precision on them (docs/quality.md).
    assert registration.quality > 0.9
    assert registration.valid == (registration.quality >= registrar.min_quality)
    assert registration.valid or registration.reason.startswith('quality ')
    assert registration.quality_signals.candidate_first == 1.0


def test_a_wrong_registration_has_a_low_quality_and_is_invalid_for_it(room_pair):
    source, target, T_gt = room_pair
    wrong = transform((0.0, 0.0, 150.0), (4.0, -3.0, 1.0)) @ T_gt
    config = config_from_dotted(
        {
            **NO_FALLBACKS,
            **GATED,
            'validation.min_fitness': 0.0,
            'validation.min_condition_ratio': 0.0,
        }
    )
    probe = Registrar(config, model=FixedNetwork(np.eye(4)))
    registrar = Registrar(config, model=network_giving(probe, source, target, wrong))
    registration = registrar.register(source, target)
    assert not within_tolerance(registration.T_target_source, T_gt, 10.0)
    assert 0.0 <= registration.quality < 0.5
    assert not registration.valid
    assert registration.reason.startswith(f'quality {registration.quality:.3f} < ')


def test_the_gate_is_off_by_default(room_pair):
    source, target, T_gt = room_pair
    never = constant_quality(-20.0)
    network = network_giving(Registrar(model=FixedNetwork(np.eye(4))), source, target, T_gt)
    config = config_from_dotted({'validation.min_quality': 0.5})
    gated = Registrar(config, model=network, quality=never)
    assert gated.min_quality == 0.5
    rejected = gated.register(source, target)
    assert rejected.quality < 1e-6
    assert rejected.reason.startswith('quality 0.000 < validation.min_quality 0.5')
    off = Registrar(model=network, quality=never)  # the default: the gate is off
    accepted = off.register(source, target)
    assert accepted.valid, accepted.reason
