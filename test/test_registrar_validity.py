"""Tests of ropnet_core.registration: unusable clouds, broken network outputs and a low
fitness are refused with a reason; degenerate geometry is invalid despite a good fitness.
"""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform as transform
from icp_double import synthetic_scene
from registrar_doubles import (
    DEGENERACY_CONFIG,
    DEGENERATE,
    ONE_START,
    STARTS_ONLY,
    FixedNetwork,
    IcpNetwork,
    network_at,
)
from synthetic_scenes import room

from ropnet_core.errors import InputError
from ropnet_core.registration import Registrar, RegistrarConfig, rigidity_error
from ropnet_core.registration.config import config_from_dotted, replace_dotted

# ------------------------------------------------------------------------------------------
# Invalid inputs and results


@pytest.mark.parametrize(
    'cloud, message',
    [
        (np.zeros((0, 3)), 'too few usable points'),
        (np.ones((1, 3)), 'too few usable points'),
        (np.full((1000, 3), np.nan), 'too few usable points: 0 of 1000'),
        (np.linspace(-1, 1, 1000)[:, None] * [3.0, 1.0, 0.5], 'collinear'),
        (np.zeros((1000, 4)), r'shape \(N, 3\)'),
    ],
)
def test_unusable_clouds_raise_input_errors(scan_pair, cloud, message):
    registrar = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    with pytest.raises(InputError, match=message):
        registrar.register(cloud, scan_pair[1])
    with pytest.raises(InputError, match=message):
        registrar.register(scan_pair[0], cloud)


@pytest.mark.parametrize('refine', [True, False])
def test_low_fitness_is_invalid_with_a_reason(scan_pair, refine):
    source, target, _ = scan_pair
    # Without the feature candidate (which finds this shift) nothing reaches 50 m.
    registrar = Registrar(
        config_from_dotted({'refine.enabled': refine, 'features.enabled': False}),
        model=FixedNetwork(np.eye(4)),
    )
    registration = registrar.register(source + [50.0, 0.0, 0.0], target)
    assert not registration.valid
    assert registration.reason.startswith('fitness 0.000 < min_fitness 0.3')
    assert registration.fitness == 0.0 and registration.inlier_rmse == float('inf')
    assert np.isfinite(registration.T_target_source).all()


@pytest.mark.parametrize(
    'T, overlap, message',
    [
        (np.full((4, 4), np.nan), 0.5, 'non-finite or non-rigid transform'),
        (np.diag([1.1, 1.1, 1.1, 1.0]), 0.5, 'non-finite or non-rigid transform'),
        (np.diag([1.0, 1.0, -1.0, 1.0]), 0.5, 'non-finite or non-rigid transform'),
        (np.eye(4), float('nan'), 'non-finite overlap scores'),
    ],
)
def test_broken_network_outputs_are_invalid_never_nan(scan_pair, T, overlap, message):
    source, target, _ = scan_pair
    registrar = Registrar(ONE_START, model=FixedNetwork(T, overlap))
    registration = registrar.register(source, target)
    assert not registration.valid
    assert message in registration.reason
    for array in (registration.T_target_source, registration.T_coarse, registration.overlap_score):
        assert np.isfinite(array).all()
    assert not np.isnan(registration.fitness) and not np.isnan(registration.inlier_rmse)
    assert rigidity_error(registration.T_target_source) < 1e-12


# ------------------------------------------------------------------------------------------
# Degenerate geometry: high fitness, but a motion the surfaces cannot pin down


def box_scene(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """The room of :func:`room`: well posed."""
    return room(n, seed=int(rng.integers(1000)))


@pytest.mark.parametrize('refine', [True, False])
@pytest.mark.parametrize('scene', DEGENERATE)
def test_degenerate_geometry_is_invalid_despite_a_good_fitness(scene, refine):
    rng = np.random.default_rng(7)
    target, source = DEGENERATE[scene](rng), DEGENERATE[scene](rng)
    registrar = Registrar(
        config_from_dotted({'refine.enabled': refine, **DEGENERACY_CONFIG}),
        model=FixedNetwork(np.eye(4)),
    )
    registration = registrar.register(source, target)
    assert registration.fitness >= 0.3
    assert not registration.valid
    assert 0.0 <= registration.condition_ratio < 0.015
    assert registration.reason.startswith('degenerate geometry: ')
    assert registration.reason.endswith(
        f'condition ratio {registration.condition_ratio:.2g} < min_condition_ratio 0.02'
    )
    # 0 switches the check off: the same registration is then valid.
    off = Registrar(
        config_from_dotted(
            {'refine.enabled': refine, 'validation.min_condition_ratio': 0.0, **DEGENERACY_CONFIG}
        ),
        model=FixedNetwork(np.eye(4)),
    )
    unchecked = off.register(source, target)
    assert unchecked.valid and unchecked.reason == ''
    assert unchecked.condition_ratio == pytest.approx(registration.condition_ratio)


@pytest.mark.parametrize('refine', [True, False])
def test_well_posed_room_passes_the_degeneracy_check(scan_pair, refine):
    source, target, _ = scan_pair
    registrar = Registrar(config_from_dotted({'refine.enabled': refine}), model=IcpNetwork())
    registration = registrar.register(source, target)
    assert registration.valid, registration.reason
    assert registration.condition_ratio > 0.06
    rng = np.random.default_rng(3)
    box = Registrar(
        config_from_dotted({'refine.enabled': refine, **DEGENERACY_CONFIG}),
        model=FixedNetwork(np.eye(4)),
    ).register(box_scene(rng), box_scene(rng))
    assert box.valid, box.reason
    assert box.condition_ratio > 0.06


def test_icp_corrects_a_start_whose_error_the_fitness_gate_cannot_see():
    # A still sensor in a 12 m room on a 23 cm voxel, two samplings of the same surfaces, the
    # network 4 cm off: ICP finds the true pose at a lower RMSE, but loses 0.7 % of the inliers
    # counted within one voxel, which cannot see 4 cm.
    rng = np.random.default_rng(1)
    source = synthetic_scene(3000, seed=1) + rng.normal(0, 0.005, (3000, 3))
    target = synthetic_scene(3000, seed=2) + rng.normal(0, 0.005, (3000, 3))
    config = config_from_dotted(
        {'preparation.num_points': 256, 'preparation.max_dense_points': 2000}
    )
    preparer = Registrar(config, model=FixedNetwork(np.eye(4)))
    src, tgt = preparer.prepare(source), preparer.prepare(target)
    network = network_at(preparer, src, tgt, transform((0, 0, 0), (0.04, 0.0, 0.0)))
    corrected = Registrar(config, model=network).register(src, tgt)
    assert corrected.valid and np.linalg.norm(corrected.T_target_source[:3, 3]) < 0.01
    strict = replace_dotted(config, {'refine.fitness_tolerance': 0.0})
    kept = Registrar(strict, model=network).register(src, tgt)
    np.testing.assert_allclose(kept.T_target_source, kept.T_coarse, atol=1e-9)
    assert np.linalg.norm(kept.T_target_source[:3, 3]) == pytest.approx(0.04, abs=1e-6)


def test_failed_registrations_report_a_zero_condition_ratio(scan_pair):
    source, target, _ = scan_pair
    broken = Registrar(ONE_START, model=FixedNetwork(np.full((4, 4), np.nan)))
    assert broken.register(source, target).condition_ratio == 0.0
    far = Registrar(STARTS_ONLY, model=FixedNetwork(np.eye(4)))
    registration = far.register(source + [50.0, 0.0, 0.0], target)
    assert registration.condition_ratio == 0.0
    assert registration.reason.startswith('fitness 0.000')
