"""Tests of ropnet_core.registration: the config, the normalisation round trip, the recovery of
known transforms and the result with a real network.

No trained checkpoint is needed: the network is either a small ROPNet with fixed random weights
(its transforms are meaningless, but they must not depend on the units or origin of the input)
or a stand-in module of ``registrar_doubles`` that estimates the motion in the normalised frame
by other means. The invalid inputs and degenerate geometry are in ``test_registrar_validity``,
the caller's initial guess and the extra ICP starts in ``test_registrar_starts``, the last
candidates and the trace in ``test_registrar_candidates``.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from icp_double import make_transform as transform
from registrar_doubles import FixedNetwork, IcpNetwork, from_units, to_units
from synthetic_scenes import SMALL_MODEL, errors

from ropnet_core.config import config_from_dict
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.model import ROPNet
from ropnet_core.registration import (
    PreparedCloud,
    Registrar,
    RegistrarConfig,
    Registration,
    StartsConfig,
    ValidationConfig,
    native_bf16,
    project_to_rotation,
    rigidity_error,
)
from ropnet_core.registration.config import config_from_dotted, field_paths, replace_dotted


def lattice_room(seed: int, shift_cells: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """(N, 3) jittered lattice (spacing 1, jitter +-0.2) on a floor, two walls and a box.

    With a voxel equal to the spacing every point keeps its own voxel, far from voxel borders,
    whatever scale and offset the cloud is given: downsampling is then exactly equivariant.
    """
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(30), np.arange(24), indexing='ij')
    floor = np.c_[i.ravel(), j.ravel(), np.zeros(i.size)]
    i, k = np.meshgrid(np.arange(30), np.arange(1, 10), indexing='ij')
    wall_a = np.c_[i.ravel(), np.full(i.size, 23), k.ravel()]
    j, k = np.meshgrid(np.arange(24), np.arange(1, 10), indexing='ij')
    wall_b = np.c_[np.zeros(j.size), j.ravel(), k.ravel()]
    box = np.stack(
        np.meshgrid(np.arange(8, 12), np.arange(5, 9), np.arange(1, 5), indexing='ij'), -1
    ).reshape(-1, 3)
    cells = np.unique(np.vstack([floor, wall_a, wall_b, box]), axis=0) + shift_cells
    return cells + rng.uniform(-0.2, 0.2, cells.shape)


def scaled(source, target, T_gt, scale, offset):
    """The pair in other units (x scale) around another origin (+ offset, both clouds)."""
    return source * scale + offset, target * scale + offset, to_units(T_gt, scale, offset)


# ------------------------------------------------------------------------------------------
# Config


def test_config_from_yaml_dict():
    config = config_from_dict(
        RegistrarConfig,
        {
            'preparation': {'voxel_size_m': 0.1, 'sampling': 'fps', 'max_range_m': 30},
            'network': {'num_iters': 1, 'checkpoint': 'weights.pt'},
            'refine': {'enabled': False},
            'starts': {'turn_angles_deg': [45, -45]},
        },
    )
    assert config.preparation.voxel_size_m == 0.1 and config.preparation.sampling == 'fps'
    assert config.network.num_iters == 1 and config.network.checkpoint == 'weights.pt'
    assert config.preparation.max_range_m == 30.0 and config.refine.enabled is False
    assert config.starts.turn_angles_deg == (45, -45)
    assert config.features == RegistrarConfig().features  # sections not given keep defaults
    assert RegistrarConfig().preparation.num_points == 717
    assert RegistrarConfig().validation.min_condition_ratio == 0.02
    assert RegistrarConfig().refine.objective == 'symmetric'
    assert RegistrarConfig().network.bf16 is None  # auto: native bf16 hardware only


def test_dotted_names_build_and_replace_the_nested_config():
    config = config_from_dotted({'refine.max_iters': 20, 'starts': {'count': 2}, 'seed': 3})
    assert config.refine.max_iters == 20 and config.starts.count == 2 and config.seed == 3
    assert config.starts.margin == StartsConfig().margin
    changed = replace_dotted(config, {'starts.margin': 0.2, 'validation.min_fitness': 0.5})
    assert changed.starts == StartsConfig(count=2, margin=0.2)
    assert changed.validation == ValidationConfig(min_fitness=0.5)
    assert changed.refine == config.refine and config.starts.margin == StartsConfig().margin
    assert len(field_paths()) == 58 and 'refine.max_iters' in field_paths()
    with pytest.raises(InputError, match='unknown keys'):
        config_from_dotted({'refine.gate': 3.0})
    with pytest.raises(InputError, match='RefineConfig.max_iters'):
        replace_dotted(config, {'refine.max_iters': -1})


def test_bf16_auto_follows_the_hardware(small_ropnet) -> None:
    auto = Registrar(RegistrarConfig(), model=small_ropnet)
    assert auto.bf16 == native_bf16(torch.device('cpu'))
    assert Registrar(config_from_dotted({'network.bf16': False}), model=small_ropnet).bf16 is False
    assert Registrar(config_from_dotted({'network.bf16': True}), model=small_ropnet).bf16 is True
    assert native_bf16(torch.device('meta')) is False


@pytest.mark.parametrize(
    'data, message',
    [
        ({'preparation': {'sampling': 'grid'}}, 'PreparationConfig.sampling'),
        ({'preparation': {'orient_normals': 'inward'}}, 'PreparationConfig.orient_normals'),
        ({'validation': {'min_fitness': 1.5}}, 'ValidationConfig.min_fitness'),
        ({'validation': {'min_condition_ratio': -0.1}}, 'ValidationConfig.min_condition_ratio'),
        ({'validation': {'min_condition_ratio': 2.0}}, 'ValidationConfig.min_condition_ratio'),
        (
            {'validation': {'min_condition_ratio': float('nan')}},
            'ValidationConfig.min_condition_ratio',
        ),
        ({'preparation': {'num_points': 4}}, 'PreparationConfig.num_points'),
        ({'preparation': {'voxel_size_m': -1.0}}, 'PreparationConfig.voxel_size_m'),
        ({'preparation': {'voxel_size_m': 'big'}}, 'PreparationConfig.voxel_size_m'),
        ({'network': {'num_iters': 0}}, 'NetworkConfig.num_iters'),
        ({'network': {'device': 'toaster'}}, 'NetworkConfig.device'),
        (
            {'preparation': {'min_range_m': 5.0, 'max_range_m': 2.0}},
            'PreparationConfig.max_range_m .2.0. must exceed',
        ),
        ({'refine': {'enabled': 'yes'}}, 'RefineConfig.enabled'),
        ({'network': {'compile': 1}}, 'NetworkConfig.compile'),
        ({'network': {'bf16': 'on'}}, 'NetworkConfig.bf16'),
        ({'refine': {'objective': 'point'}}, 'RefineConfig.objective'),
        ({'refine': {'step_damping': -0.01}}, 'RefineConfig.step_damping'),
        ({'refine': {'step_damping': float('inf')}}, 'RefineConfig.step_damping'),
        ({'starts': {'candidates': 0}}, 'StartsConfig.candidates'),
        ({'starts': {'turn_candidates': -1}}, 'StartsConfig.turn_candidates'),
        ({'starts': {'tight_corr_voxels': -1.0}}, 'StartsConfig.tight_corr_voxels'),
        ({'refine': {'drift_penalty': float('nan')}}, 'RefineConfig.drift_penalty'),
        ({'starts': {'turn_margin': -0.1}}, 'StartsConfig.turn_margin'),
        ({'starts': {'turn_angles_deg': ['30', 60]}}, 'StartsConfig.turn_angles_deg'),
        ({'features': {'enabled': 'on'}}, 'FeaturesConfig.enabled'),
        ({'features': {'radii_voxels': [6.0, 0.0]}}, 'FeaturesConfig.radii_voxels'),
        ({'features': {'matches': ['nearest']}}, 'FeaturesConfig.matches'),
        ({'features': {'candidates': 0}}, 'FeaturesConfig.candidates'),
        ({'features': {'max_points': 4}}, 'FeaturesConfig.max_points'),
        ({'features': {'reach_deg': -1.0}}, 'FeaturesConfig.reach_deg'),
        ({'network_turns': {'count': -1}}, 'NetworkTurnsConfig.count'),
        ({'network_turns': {'candidates': 0}}, 'NetworkTurnsConfig.candidates'),
        ({'network_turns': {'angle_deg': float('nan')}}, 'NetworkTurnsConfig.angle_deg'),
        ({'network_turns': {'margin': -0.1}}, 'NetworkTurnsConfig.margin'),
        ({'refine': {'fitness_tolerance': -0.01}}, 'RefineConfig.fitness_tolerance'),
        ({'refine': {'fitness_tolerance': 1.5}}, 'RefineConfig.fitness_tolerance'),
        ({'voxel': 0.1}, 'unknown keys'),
        ({'refine': {'gate': 3.0}}, r'RefineConfig: unknown keys \[.gate.\]'),
        ({'refine': False}, 'RegistrarConfig.refine must be a mapping'),
        ({'seed': -1}, 'RegistrarConfig.seed'),
    ],
)
def test_config_rejects_bad_values(data, message):
    with pytest.raises(InputError, match=message):
        config_from_dict(RegistrarConfig, data)


def test_missing_checkpoint_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match='does not exist'):
        Registrar(config_from_dotted({'network.checkpoint': str(tmp_path / 'missing.pt')}))


def test_rigidity_helpers():
    T = transform((10, 20, 30), (1, 2, 3))
    assert rigidity_error(T) < 1e-12
    noisy = T.copy()
    noisy[:3, :3] *= 1.0005
    assert 1e-4 < rigidity_error(noisy) < 2e-3
    np.testing.assert_allclose(project_to_rotation(noisy), T, atol=1e-9)
    assert rigidity_error(np.full((4, 4), np.nan)) == float('inf')
    reflection = np.diag([1.0, 1.0, -1.0, 1.0])
    assert rigidity_error(reflection) > 1


# ------------------------------------------------------------------------------------------
# Normalisation: exact round trip and invariance


@pytest.mark.parametrize(
    'scale, offset', [(1.0, (0.0, 0.0, 0.0)), (0.01, (3.0, -1.0, 2.0)), (1000.0, (2e5, 1e5, -3e4))]
)
def test_network_transform_comes_back_exactly_in_metres(scan_pair, scale, offset):
    source, target, T_gt = scaled(*scan_pair, scale, np.array(offset))
    probe = Registrar(config_from_dotted({'refine.enabled': False}), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    _, _, centre, s = probe.network.pair_input(src, tgt)
    S = np.diag([s, s, s, 1.0])
    S[:3, 3] = -s * centre
    network = FixedNetwork(S @ T_gt @ np.linalg.inv(S))
    registration = Registrar(
        config_from_dotted({'refine.enabled': False}), model=network
    ).register(src, tgt)
    # The network saw the pair inside the unit sphere ...
    seen_src, seen_tgt = network.inputs[0]
    radius = torch.cat([seen_src[0, :, :3], seen_tgt[0, :, :3]]).norm(dim=1).max()
    assert float(radius) == pytest.approx(1.0, abs=1e-6)
    # ... and its normalised transform is T_gt again in the input's units.
    rot, trans = errors(registration.T_target_source, T_gt)
    assert rot < 1e-4
    assert trans < 1e-5 * scale
    np.testing.assert_allclose(registration.T_coarse, registration.T_target_source, atol=1e-12)


@pytest.mark.parametrize('sampling', ['random', 'fps'])
def test_scale_does_not_change_the_network_transform(small_ropnet, sampling):
    source, target = lattice_room(0), lattice_room(1, shift_cells=(2, -1, 0))[100:]
    results = {}
    for scale in (1.0, 2.0**-3, 2.0**6):
        config = config_from_dotted(
            {
                'preparation.voxel_size_m': scale,
                'preparation.num_points': 256,
                'preparation.sampling': sampling,
                'preparation.orient_normals': 'outward',
                'refine.enabled': False,
                'validation.min_fitness': 0.0,
            }
        )
        registrar = Registrar(config, model=small_ropnet)
        results[scale] = registrar.register(source * scale, target * scale)
    base = results[1.0]
    assert not np.allclose(base.T_coarse, np.eye(4), atol=1e-3)  # a real network output
    for scale, registration in results.items():
        # Power-of-two scales are exact in floating point: the network input is identical.
        np.testing.assert_array_equal(
            registration.T_target_source[:3, :3], base.T_target_source[:3, :3]
        )
        np.testing.assert_array_equal(
            registration.T_target_source[:3, 3], base.T_target_source[:3, 3] * scale
        )
        np.testing.assert_array_equal(registration.overlap_score, base.overlap_score)
        np.testing.assert_array_equal(registration.representative_idx, base.representative_idx)


def test_scale_and_offset_do_not_change_the_network_transform(small_ropnet):
    source, target = lattice_room(2), lattice_room(3, shift_cells=(1, 2, 0))[:-150]
    results = []
    for scale, offset in (
        (1.0, (0.0, 0.0, 0.0)),
        (0.037, (5.0, -2.0, 1.0)),
        (370.0, (1e5, -4e4, 2e3)),
    ):
        config = config_from_dotted(
            {
                'preparation.voxel_size_m': scale,
                'preparation.num_points': 256,
                'preparation.orient_normals': 'outward',
                'refine.enabled': False,
                'validation.min_fitness': 0.0,
            }
        )
        registrar = Registrar(config, model=small_ropnet)
        shift = np.array(offset)
        registration = registrar.register(source * scale + shift, target * scale + shift)
        results.append((from_units(registration.T_target_source, scale, shift), registration))
    T0, base = results[0]
    assert not np.allclose(T0[:3, :3], np.eye(3), atol=1e-3)
    for T, registration in results[1:]:
        # Equal up to the network's float32 rounding (the clouds span 30 units).
        np.testing.assert_allclose(T[:3, :3], T0[:3, :3], atol=1e-5)
        np.testing.assert_allclose(T[:3, 3], T0[:3, 3], atol=3e-4)
        np.testing.assert_allclose(registration.overlap_score, base.overlap_score, atol=1e-5)
        np.testing.assert_array_equal(registration.representative_idx, base.representative_idx)


# ------------------------------------------------------------------------------------------
# Recovery of known transforms


@pytest.mark.parametrize(
    'scale, offset', [(1.0, (0.0, 0.0, 0.0)), (0.02, (1.0, 2.0, -3.0)), (500.0, (1e5, -2e5, 3e3))]
)
def test_known_transforms_are_recovered_at_any_scale_and_offset(scan_pair, scale, offset):
    shift = np.array(offset)
    source, target, _ = scaled(*scan_pair, scale, shift)
    T_gt = scan_pair[2]
    coarse = Registrar(config_from_dotted({'refine.enabled': False}), model=IcpNetwork()).register(
        source, target
    )
    refined = Registrar(RegistrarConfig(), model=IcpNetwork()).register(source, target)
    # Errors in metres, around the clouds (a shifted origin would turn rotation errors into
    # translation errors).
    rot_c, trans_c = errors(from_units(coarse.T_target_source, scale, shift), T_gt)
    rot_r, trans_r = errors(from_units(refined.T_target_source, scale, shift), T_gt)
    assert rot_c < 1.0 and trans_c < 0.05  # estimated on ~700 points per cloud
    assert rot_r < 0.1 and trans_r < 0.01  # refined on the dense clouds
    assert rot_r < rot_c and trans_r < trans_c
    np.testing.assert_allclose(
        from_units(refined.T_coarse, scale, shift),
        from_units(coarse.T_target_source, scale, shift),
        atol=1e-6,
    )
    for registration in (coarse, refined):
        assert registration.valid and registration.reason == ''
        assert registration.fitness > 0.8
    assert refined.fitness >= coarse.fitness
    assert refined.inlier_rmse < coarse.inlier_rmse


# ------------------------------------------------------------------------------------------
# The result with a real (random-weight) ROPNet


@pytest.mark.parametrize('bf16', [False, True])
def test_registration_fields_with_a_ropnet(small_ropnet, scan_pair, bf16):
    source, target, _ = scan_pair
    source = source.copy()
    source[::50] = np.nan
    registrar = Registrar(
        config_from_dotted(
            {'preparation.num_points': 200, 'validation.min_fitness': 0.0, 'network.bf16': bf16}
        ),
        model=small_ropnet,
    )
    registration = registrar.register(source, target)
    assert isinstance(registration, Registration)
    T = registration.T_target_source
    assert T.shape == (4, 4) and T.dtype == np.float64
    assert rigidity_error(T) < 1e-12
    score = registration.overlap_score
    assert score.shape == (source.shape[0],) and score.dtype == np.float32
    assert np.isfinite(score).all() and score.min() >= 0 and score.max() <= 1
    assert (score[::50] == 0).all() and (score[1::50] > 0).all()
    idx = registration.representative_idx
    assert idx.dtype == np.int64 and 0 < idx.shape[0] <= 200
    assert np.isfinite(source[idx]).all()
    assert 0 <= registration.fitness <= 1 and np.isfinite(registration.inlier_rmse)
    assert set(registration.timings_s) == {'prepare', 'network', 'refine', 'total'}
    assert all(v >= 0 for v in registration.timings_s.values())
    assert registration.valid


@pytest.mark.slow
def test_a_compiled_network_registers_like_the_eager_one(scan_pair):
    source, target, _ = scan_pair
    torch.manual_seed(0)
    eager_model = ROPNet(SMALL_MODEL).eval()
    config = config_from_dotted(
        {
            'preparation.num_points': 200,
            'validation.min_fitness': 0.0,
            'network.bf16': False,
            'refine.enabled': False,
        }
    )
    eager = Registrar(config, model=eager_model)
    compiled = Registrar(
        replace_dotted(config, {'network.compile': True}), model=copy.deepcopy(eager_model)
    )
    if not compiled.compiled:
        pytest.skip('no C++ compiler for torch.compile on this machine')
    assert not eager.compiled
    expected = eager.register(source, target)
    got = compiled.register(source, target)
    # Fused kernels round differently; the FMR's top-k choices and the pose must not move.
    np.testing.assert_array_equal(got.representative_idx, expected.representative_idx)
    np.testing.assert_allclose(got.T_target_source, expected.T_target_source, atol=1e-4)
    np.testing.assert_allclose(got.overlap_score, expected.overlap_score, atol=1e-4)


def test_warm_up_runs_the_network_once_at_the_configured_size(small_ropnet, monkeypatch):
    registrar = Registrar(config_from_dotted({'preparation.num_points': 150}), model=small_ropnet)
    shapes = []
    forward = ROPNet.forward

    def spy(self, src, tgt, *args, **kwargs):
        shapes.append((tuple(src.shape), tuple(tgt.shape), torch.is_inference_mode_enabled()))
        return forward(self, src, tgt, *args, **kwargs)

    monkeypatch.setattr(ROPNet, 'forward', spy)
    seconds = registrar.warm_up()
    assert shapes == [((1, 150, 6), (1, 150, 6), True)]
    assert 0.0 <= seconds < 60.0


def test_prepared_clouds_are_reused_unchanged(small_ropnet, scan_pair, monkeypatch):
    source, target, _ = scan_pair
    registrar = Registrar(config_from_dotted({'preparation.num_points': 200}), model=small_ropnet)
    from_arrays = registrar.register(source, target)
    src, tgt = registrar.prepare(source), registrar.prepare(target)
    before = {name: getattr(tgt, name).copy() for name in ('points', 'normals', 'sample_idx')}
    assert isinstance(src, PreparedCloud)

    def no_prepare(cloud):
        raise AssertionError('prepare called for a prepared cloud')

    monkeypatch.setattr(registrar, 'prepare', no_prepare)
    # One frame as the target of a pair and as the source of the next.
    first = registrar.register(src, tgt)
    second = registrar.register(tgt, src)
    np.testing.assert_array_equal(first.T_target_source, from_arrays.T_target_source)
    np.testing.assert_array_equal(first.overlap_score, from_arrays.overlap_score)
    assert first.timings_s['prepare'] < 1e-3
    assert second.overlap_score.shape == (target.shape[0],)
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(tgt, name), value)
