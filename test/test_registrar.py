"""Tests of ropnet_core.registration: config, normalisation round trip, recovery, validity,
reuse, the candidate stages and the trace.

No trained checkpoint is needed: the network is either a small ROPNet with fixed random weights
(its transforms are meaningless, but they must not depend on the units or origin of the input)
or a stand-in module that estimates the motion in the normalised frame by other means.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from icp_double import make_transform as transform
from icp_double import synthetic_scene
from synthetic_scenes import (
    SMALL_MODEL,
    corridor,
    errors,
    partial_noisy_pair,
    plane,
    room,
    sphere,
)
from torch import nn

from ropnet_core.config import config_from_dict
from ropnet_core.errors import CheckpointError, InputError
from ropnet_core.geometry import weighted_kabsch
from ropnet_core.model import ROPNet, ROPNetOutput
from ropnet_core.refine import point_to_plane_icp
from ropnet_core.registration import (
    PreparedCloud,
    Registrar,
    RegistrarConfig,
    Registration,
    StageTrace,
    StartsConfig,
    ValidationConfig,
    format_trace,
    native_bf16,
    project_to_rotation,
    rigidity_error,
)
from ropnet_core.registration.config import config_from_dotted, field_paths, replace_dotted
from ropnet_core.registration.features import cloud_features
from ropnet_core.registration.scoring import ScoredPair
from ropnet_core.registration.starts import StartsStage, start_candidates

# The fallback stages' own rules, isolated from the other starts of ``refine.all_starts``.
ONE_START = config_from_dotted({'refine.all_starts': False})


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


@pytest.fixture(scope='module')
def small_ropnet() -> ROPNet:
    torch.manual_seed(0)
    return ROPNet(SMALL_MODEL).eval()


@pytest.fixture(scope='module')
def scan_pair():
    """Two independent scans of one room, the source from a moved sensor; T_target_source."""
    T_gt = transform((2.0, -3.0, 8.0), (0.3, -0.2, 0.1))
    target = room(20000, seed=1)
    source = (room(20000, seed=2) - T_gt[:3, 3]) @ T_gt[:3, :3]
    return source, target, T_gt


def scaled(source, target, T_gt, scale, offset):
    """The pair in other units (x scale) around another origin (+ offset, both clouds)."""
    return source * scale + offset, target * scale + offset, to_units(T_gt, scale, offset)


def to_units(T: np.ndarray, scale: float, offset: np.ndarray) -> np.ndarray:
    """``A T A^-1`` with ``A x = scale x + offset``: T acting on the scaled, shifted clouds."""
    A = np.diag([scale, scale, scale, 1.0])
    A[:3, 3] = offset
    return A @ T @ np.linalg.inv(A)


def from_units(T: np.ndarray, scale: float, offset: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_units`; errors are then measured near the clouds, in metres."""
    return to_units(T, 1.0 / scale, -np.asarray(offset) / scale)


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
        ({'network_turns': {'rescue_angle_deg': -1.0}}, 'NetworkTurnsConfig.rescue_angle_deg'),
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
    # Without the feature candidate (which finds this shift, see below) nothing reaches 50 m.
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


DEGENERATE = {'plane': plane, 'corridor': corridor, 'sphere': sphere}
DEGENERACY_CONFIG = {'preparation.num_points': 256, 'preparation.max_dense_points': 2000}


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


# ------------------------------------------------------------------------------------------
# A caller's initial guess (the tracker's motion prior)


def test_initial_guess_is_refined_when_it_fits_better_than_the_network(scan_pair):
    source, target, T_gt = scan_pair
    network = FixedNetwork(transform((0, 0, 120), (0.4, 0, 0)))  # far beyond ICP's basin
    registrar = Registrar(ONE_START, model=network)
    alone = registrar.register(source, target)
    guess = T_gt @ transform((0.5, -0.5, 1.0), (0.03, -0.02, 0.0))
    helped = registrar.register(source, target, initial=guess)
    assert alone.start == 'network' and errors(alone.T_target_source, T_gt)[0] > 10.0
    assert helped.start == 'initial' and helped.valid
    assert errors(helped.T_target_source, T_gt)[0] < 0.3
    # T_coarse stays the network's estimate.
    np.testing.assert_allclose(helped.T_coarse, alone.T_coarse, atol=1e-12)


def test_a_worse_initial_guess_does_not_override_a_good_network(scan_pair):
    source, target, T_gt = scan_pair
    registrar = Registrar(RegistrarConfig(), model=IcpNetwork())
    wrong = transform((0, 0, -30), (1.0, 1.0, 0.0))
    registration = registrar.register(source, target, initial=wrong)
    assert registration.start == 'network' and registration.valid
    assert errors(registration.T_target_source, T_gt)[0] < 0.3


def test_initial_guess_rescues_a_broken_network_output(scan_pair):
    source, target, T_gt = scan_pair
    registrar = Registrar(RegistrarConfig(), model=FixedNetwork(np.full((4, 4), np.nan)))
    registration = registrar.register(source, target, initial=T_gt)
    assert registration.start == 'initial' and registration.valid
    np.testing.assert_array_equal(registration.T_coarse, np.eye(4))
    assert errors(registration.T_target_source, T_gt)[0] < 0.3


@pytest.mark.parametrize(
    'initial', [np.full((4, 4), np.nan), np.diag([2.0, 2.0, 2.0, 1.0]), np.eye(3)]
)
def test_bad_initial_guesses_are_refused(scan_pair, initial):
    source, target, _ = scan_pair
    registrar = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    with pytest.raises(InputError, match='initial must be a finite'):
        registrar.register(source, target, initial=initial)


# ------------------------------------------------------------------------------------------
# Extra ICP starts around the network's estimate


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


def network_at(
    registrar: Registrar, source: PreparedCloud, target: PreparedCloud, T: np.ndarray
) -> FixedNetwork:
    """A network whose estimate, brought back to metres by ``registrar``, is ``T``."""
    _, _, centre, scale = registrar.network.pair_input(source, target)
    return FixedNetwork(to_units(T, scale, -scale * centre))


def test_extra_starts_recover_an_estimate_outside_icps_basin():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    off = T_gt @ transform((28 / np.sqrt(3),) * 3, (0.0, 0.0, 0.0))  # 28 deg off
    network = network_at(probe, src, tgt, off)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    helped = Registrar(ONE_START, model=network).register(src, tgt)
    assert errors(alone.T_coarse, T_gt)[0] == pytest.approx(28.0, abs=1e-3)
    assert errors(alone.T_target_source, T_gt)[0] > 10.0 and not alone.restarted
    assert not alone.valid  # the wrong basin explains too little of the source
    assert helped.restarted and helped.valid and helped.start == 'network'
    assert errors(helped.T_target_source, T_gt)[0] < 1.0
    assert helped.fitness > alone.fitness
    np.testing.assert_allclose(helped.T_coarse, alone.T_coarse, atol=1e-12)


def test_extra_starts_leave_a_solved_pair_exactly_as_it_was(scan_pair):
    source, target, T_gt = scan_pair
    single = Registrar(NO_STARTS, model=IcpNetwork()).register(source, target)
    multi = Registrar(RegistrarConfig(), model=IcpNetwork()).register(source, target)
    assert not multi.restarted and multi.valid
    np.testing.assert_array_equal(multi.T_target_source, single.T_target_source)
    assert errors(multi.T_target_source, T_gt)[0] < 0.1


def test_a_start_that_slides_beyond_reach_is_discarded():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((28 / np.sqrt(3),) * 3, (0, 0, 0)))
    # The start that finds the right basin ends about 28 deg from the network's estimate: out
    # of a 15 deg reach, so no candidate is that far and the pair stays unsolved.
    registrar = Registrar(
        config_from_dotted({'starts.reach_deg': 15.0, 'starts.turn_candidates': 0}), model=network
    )
    near = registrar.register(src, tgt)
    pair = ScoredPair.of(src, tgt, registrar.config)
    candidates, _, _ = start_candidates(pair, near.T_coarse, turns=False)
    assert len(candidates) and all(errors(c, near.T_coarse)[0] <= 15.0 for c in candidates)


def test_a_tight_gate_keeps_an_estimate_that_the_wide_gate_drags_away():
    # A bowl seen from two sides, the network within 4 deg: ICP's wide first gate matches the
    # rims that do not overlap and slides 12 deg off; the same ICP with a gate of 3 voxels
    # stays in the basin, explains more of the pair and replaces it.
    source, target, T_gt = partial_noisy_pair('bowl', 0)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((3.0, -2.0, 2.0), (0.01, 0.0, 0.0)))
    wide = Registrar(NO_STARTS, model=network).register(src, tgt)
    tight = Registrar(
        replace_dotted(NO_STARTS, {'starts.tight_corr_voxels': 3.0}), model=network
    ).register(src, tgt)
    assert errors(wide.T_coarse, T_gt)[0] < 4.5
    assert errors(wide.T_target_source, T_gt)[0] > 10.0 and wide.candidate == 'first'
    assert errors(tight.T_target_source, T_gt)[0] < 2.0
    # (Valid or not: a bowl leaves the turn about its axis nearly unconstrained.)
    assert tight.candidate == 'tight' and tight.restarted


def test_a_tight_gate_equal_to_the_wide_one_is_not_run_again():
    # The same gate refines the same start to the same pose: no second ICP, and the result is
    # the one without the tight-gate ICP.
    source, target, T_gt = partial_noisy_pair('bowl', 0)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((3.0, -2.0, 2.0), (0.01, 0.0, 0.0)))
    same = replace_dotted(
        NO_STARTS, {'starts.tight_corr_voxels': NO_STARTS.refine.max_corr_voxels}
    )
    repeated = Registrar(same, model=network).register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert candidate_kinds(repeated) == [] and repeated.candidate == 'first'
    assert not stage(repeated, 'starts').ran
    np.testing.assert_array_equal(repeated.T_target_source, alone.T_target_source)
    tight = Registrar(
        replace_dotted(NO_STARTS, {'starts.tight_corr_voxels': 3.0}), model=network
    ).register(src, tgt)
    assert candidate_kinds(tight) == ['tight'] and stage(tight, 'starts').ran


def test_the_drift_penalty_keeps_a_distant_start_from_winning_on_a_small_gain():
    # The 28 deg case the near starts solve: charged per degree the winner lies from the
    # network's estimate, a gain in fitness below 28 x the penalty no longer replaces ICP's
    # result from the first estimate, which is then returned exactly as without extra starts.
    # (Far turns are priced by their own margin instead, so they are off here.)
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((28 / np.sqrt(3),) * 3, (0, 0, 0)))
    plain = replace_dotted(STARTS_ONLY, {'starts.turn_candidates': 0})
    helped = Registrar(
        replace_dotted(plain, {'refine.drift_penalty': 0.001}), model=network
    ).register(src, tgt)
    held = Registrar(
        replace_dotted(plain, {'refine.drift_penalty': 0.05}), model=network
    ).register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert helped.restarted and helped.candidate == 'near'
    assert errors(helped.T_target_source, T_gt)[0] < 1.0
    assert not held.restarted and held.candidate == 'first'
    np.testing.assert_array_equal(held.T_target_source, alone.T_target_source)


class GivenStarts(StartsStage):
    """The starts stage with its multi-start search replaced by given candidates: the
    comparison rules are the stage's own."""

    def __init__(self, near: np.ndarray, far: np.ndarray, far_fitness: np.ndarray) -> None:
        self.given = (near, far, far_fitness)

    def candidates(self, pair, T, turns):
        return self.given


def with_starts(registrar: Registrar, near, far=None, far_fitness=None) -> Registrar:
    """``registrar`` with :class:`GivenStarts` as its starts stage."""
    far = np.zeros((0, 4, 4)) if far is None else far
    far_fitness = np.zeros(len(far)) if far_fitness is None else far_fitness
    assert registrar.stages[0].name == 'starts'
    registrar.stages[0] = GivenStarts(near, far, far_fitness)
    return registrar


def test_the_candidate_that_fits_best_once_converged_wins():
    # The multi-start stage ranks a wrong pose first and a pose near the truth second: each
    # is refined to convergence, and the converged one that explains most of the pair is kept.
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    off = T_gt @ transform((28 / np.sqrt(3),) * 3, (0.0, 0.0, 0.0))
    wrong = T_gt @ transform((0.0, 0.0, 60.0), (0.0, 0.1, 0.0))
    close = T_gt @ transform((2.0, -2.0, 1.0), (0.01, 0.0, 0.0))
    ranked = np.stack([wrong, close])
    network = network_at(probe, src, tgt, off)
    chosen = with_starts(Registrar(STARTS_ONLY, model=network), ranked).register(src, tgt)
    assert chosen.restarted and chosen.valid and chosen.candidate == 'near'
    assert errors(chosen.T_target_source, T_gt)[0] < 1.0
    tried = stage(chosen, 'starts').candidates
    assert [c.kind for c in tried] == ['near', 'near'] and [c.won for c in tried] == [False, True]
    assert tried[1].score > tried[0].score
    # A candidate that explains no more of the pair than the first estimate changes nothing.
    kept = with_starts(Registrar(STARTS_ONLY, model=network), ranked[:1]).register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert not kept.restarted and candidate_kinds(kept) == ['near']
    np.testing.assert_array_equal(kept.T_target_source, alone.T_target_source)


def test_a_far_turn_recovers_a_gear_turned_by_about_a_tooth():
    # A network off by 45 deg about the gear's axis: out of the near starts' reach, so ICP
    # stays in a wrong basin; one of the turns about the target's principal axes finds the
    # right one, which explains far more of the pair.
    source, target, T_gt = partial_noisy_pair('gear', 1)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((0.0, 0.0, 45.0), (0.0, 0.0, 0.0)))
    near_only = Registrar(
        replace_dotted(STARTS_ONLY, {'starts.turn_candidates': 0}), model=network
    ).register(src, tgt)
    turned = Registrar(STARTS_ONLY, model=network).register(src, tgt)
    assert errors(near_only.T_target_source, T_gt)[0] > 20.0 and not near_only.valid
    assert errors(turned.T_target_source, T_gt)[0] < 1.0
    assert turned.valid and turned.restarted
    assert turned.fitness > near_only.fitness + 0.2


def test_a_far_candidate_must_beat_the_estimate_by_the_turn_margin():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((28 / np.sqrt(3),) * 3, (0, 0, 0)))
    close = T_gt @ transform((2.0, -2.0, 1.0), (0.01, 0.0, 0.0))
    none = np.zeros((0, 4, 4))
    taken = with_starts(Registrar(STARTS_ONLY, model=network), none, close[None], np.ones(1))
    taken = taken.register(src, tgt)
    assert taken.restarted and taken.candidate == 'far'
    assert errors(taken.T_target_source, T_gt)[0] < 1.0
    # No gain in fitness can exceed 1: the far candidate never wins, nothing changes.
    strict = replace_dotted(STARTS_ONLY, {'starts.turn_margin': 1.0})
    refused = with_starts(Registrar(strict, model=network), none, close[None], np.ones(1))
    refused = refused.register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert not refused.restarted and candidate_kinds(refused) == ['far']
    np.testing.assert_array_equal(refused.T_target_source, alone.T_target_source)
    # One that fitted far worse after the multi-start stage is not even refined.
    skipped = with_starts(Registrar(STARTS_ONLY, model=network), none, close[None], np.zeros(1))
    skipped = skipped.register(src, tgt)
    (far,) = stage(skipped, 'starts').candidates
    assert far.kind == 'far' and not far.won and np.isnan(far.score) and np.isnan(far.fitness)
    assert not skipped.restarted
    np.testing.assert_array_equal(skipped.T_target_source, alone.T_target_source)


@pytest.mark.parametrize('scene', DEGENERATE)
def test_no_far_turns_on_degenerate_geometry(scene):
    # Every turn about a sphere's centre or along a corridor fits: far starts would only let
    # the pose jump, so the multi-start stage runs the near ones alone.
    rng = np.random.default_rng(7)
    target, source = DEGENERATE[scene](rng), DEGENERATE[scene](rng)
    registration = Registrar(
        config_from_dotted({'refine.fallback_below_fitness': 1.0, **DEGENERACY_CONFIG}),
        model=FixedNetwork(np.eye(4)),
    ).register(source, target)
    starts = stage(registration, 'starts')
    assert starts.ran and 'no far turns' in starts.note
    assert 'far' not in candidate_kinds(registration)


def test_extra_starts_run_only_when_the_first_refinement_fits_poorly(scan_pair):
    source, target, _ = scan_pair
    fits = Registrar(ONE_START, model=IcpNetwork()).register(source, target)
    assert fits.fitness >= ONE_START.refine.fallback_below_fitness
    assert not stage(fits, 'starts').ran and candidate_kinds(fits) == []
    always = Registrar(
        config_from_dotted({'refine.all_starts': False, 'refine.fallback_below_fitness': 1.0}),
        model=IcpNetwork(),
    ).register(source, target)
    assert stage(always, 'starts').ran and 'near' in candidate_kinds(always)
    assert not always.restarted


# ------------------------------------------------------------------------------------------
# The network on turned copies of the source

NETWORK_TURNS_ONLY = replace_dotted(NO_STARTS, {'network_turns.count': 6})
"""ICP from the first estimate, then the network on turned copies of the source; nothing else."""


class UndoingNetwork(nn.Module):
    """Returns ``T`` for the first source it sees and, for a rigidly moved copy ``A x`` of
    it (same points, same order), ``T A^-1``: the estimate a perfect network would give."""

    def __init__(self, T: np.ndarray) -> None:
        super().__init__()
        self.T = torch.as_tensor(T, dtype=torch.float64)
        self.first: torch.Tensor | None = None
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, src, tgt, num_iters=None, target_overlap=True) -> ROPNetOutput:
        self.calls.append((src.clone(), tgt.clone()))
        if self.first is None:
            self.first = src[0, :, :3].double()
        copies = src[..., :3].double()
        back_r, back_t = weighted_kabsch(copies, self.first.expand_as(copies))  # A^-1
        back = torch.eye(4, dtype=torch.float64).repeat(len(src), 1, 1)
        back[:, :3, :3], back[:, :3, 3] = back_r, back_t
        out = network_output(np.eye(4), src.shape[1], tgt.shape[1])
        return dataclasses.replace(out, T_target_source=(self.T @ back).float())


def test_turned_copies_undo_their_turn_exactly(scan_pair):
    source, target, _ = scan_pair
    T_network = transform((4.0, -3.0, 2.0), (0.05, 0.02, -0.01))
    network = UndoingNetwork(T_network)
    registrar = Registrar(
        config_from_dotted({'network_turns.count': 4, 'network_turns.angle_deg': 30.0}),
        model=network,
    )
    src, tgt = registrar.prepare(source), registrar.prepare(target)
    first = registrar.register(src, tgt)
    estimates = registrar.network.turn_estimates(src, tgt, 4, 30.0)
    (src0, tgt0), (copies, targets) = network.calls[0], network.calls[-1]
    # One batch of copies against the one target, which the network shares between them.
    assert copies.shape == (4, *src0.shape[1:])
    torch.testing.assert_close(targets, tgt0, rtol=0, atol=0)
    centroid = src0[0, :, :3].double().mean(dim=0)
    for turned_copy in copies.double():
        # Each copy is the sample turned by 30 deg about its centroid, normals with it.
        rot, trans = weighted_kabsch(src0[:, :, :3].double(), turned_copy[None, :, :3])
        angle = np.degrees(np.arccos(np.clip((torch.trace(rot[0]).item() - 1) / 2, -1, 1)))
        assert angle == pytest.approx(30.0, abs=1e-3)
        torch.testing.assert_close(rot[0] @ centroid + trans[0], centroid, rtol=0, atol=1e-5)
        torch.testing.assert_close(
            turned_copy[:, 3:], src0[0, :, 3:].double() @ rot[0].T, rtol=0, atol=1e-5
        )
    # The network's estimate for each copy, the turn undone, is the first estimate (m).
    assert estimates.shape == (4, 4, 4)
    for estimate in estimates:
        np.testing.assert_allclose(estimate, first.T_coarse, atol=1e-4)


def test_a_turned_copy_recovers_a_pose_the_first_pass_missed():
    # A chair turned 40 deg about y: the stand-in network (ICP from identity in the normalised
    # frame) ends 80 deg off on the pair as it is, but a copy turned 30 deg sets it in the
    # right basin; that estimate, refined, explains far more of the pair.
    source, target, T_gt = partial_noisy_pair('chair', 0)
    turn = transform((0.0, 40.0, 0.0), (0.0, 0.0, 0.0))
    source = np.c_[source[:, :3] @ turn[:3, :3].T, source[:, 3:] @ turn[:3, :3].T]
    T_gt = T_gt @ np.linalg.inv(turn)
    alone = Registrar(NO_STARTS, model=IcpNetwork()).register(source, target)
    found = Registrar(NETWORK_TURNS_ONLY, model=IcpNetwork()).register(source, target)
    assert errors(alone.T_target_source, T_gt)[0] > 45.0 and not alone.valid
    assert found.candidate == 'network_turn' and found.restarted and found.valid
    assert errors(found.T_target_source, T_gt)[0] < 1.0
    assert found.fitness > alone.fitness + 0.1 and found.timings_s['network_turns'] > 0.0
    assert 'rescue' not in found.timings_s  # valid after the 30 deg copies: no farther ones
    np.testing.assert_allclose(found.T_coarse, alone.T_coarse, atol=1e-12)
    # With a margin no gain can reach, the turned copies change nothing.
    refused = Registrar(
        replace_dotted(NETWORK_TURNS_ONLY, {'network_turns.margin': 1.0}), model=IcpNetwork()
    ).register(source, target)
    assert refused.candidate == 'first' and not refused.restarted
    np.testing.assert_array_equal(refused.T_target_source, alone.T_target_source)


def test_farther_copies_rescue_a_pair_that_would_be_rejected():
    # The chair turned 100 deg about y: the stand-in network ends 80 deg off, no copy turned
    # 30 deg reaches the right basin and the pair would be rejected for its fitness; the
    # copies turned rescue_turn_deg (60 deg) do reach it.
    source, target, T_gt = partial_noisy_pair('chair', 0)
    turn = transform((0.0, 100.0, 0.0), (0.0, 0.0, 0.0))
    source = np.c_[source[:, :3] @ turn[:3, :3].T, source[:, 3:] @ turn[:3, :3].T]
    T_gt = T_gt @ np.linalg.inv(turn)
    config = replace_dotted(NETWORK_TURNS_ONLY, {'network_turns.rescue_angle_deg': 0.0})
    without = Registrar(config, model=IcpNetwork()).register(source, target)
    assert errors(without.T_target_source, T_gt)[0] > 45.0 and not without.valid
    assert without.fitness < config.validation.min_fitness and 'rescue' not in without.timings_s
    rescued = Registrar(NETWORK_TURNS_ONLY, model=IcpNetwork()).register(source, target)
    assert NETWORK_TURNS_ONLY.network_turns.rescue_angle_deg == 60.0
    assert rescued.candidate == 'rescue' and rescued.restarted and rescued.valid
    assert errors(rescued.T_target_source, T_gt)[0] < 1.0
    assert rescued.fitness > config.validation.min_fitness and rescued.timings_s['rescue'] > 0.0
    # The copies are turned by rescue_turn_deg: at 30 deg they are the first copies again.
    same = Registrar(
        replace_dotted(NETWORK_TURNS_ONLY, {'network_turns.rescue_angle_deg': 30.0}),
        model=IcpNetwork(),
    ).register(source, target)
    assert not same.valid and same.candidate == without.candidate
    np.testing.assert_array_equal(same.T_target_source, without.T_target_source)
    # A rescue that would leave the pair rejected changes nothing: here no pose reaches 0.9.
    strict = replace_dotted(NETWORK_TURNS_ONLY, {'validation.min_fitness': 0.9})
    kept = Registrar(strict, model=IcpNetwork()).register(source, target)
    assert kept.timings_s['rescue'] > 0.0 and kept.candidate == without.candidate
    np.testing.assert_array_equal(kept.T_target_source, without.T_target_source)


# ------------------------------------------------------------------------------------------
# The feature candidate (FPFH matches + FGR), independent of the network's estimate

NO_TURNS = config_from_dotted(
    {'refine.all_starts': False, 'starts.turn_candidates': 0, 'network_turns.count': 0}
)
"""Near starts and the feature candidate; no far turns, no network on turned copies."""


@pytest.fixture(scope='module')
def far_off_sofa():
    """A sofa pair, prepared, and a network 60 deg off: beyond the near starts' reach."""
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((60 / np.sqrt(3),) * 3, (0, 0, 0)))
    return src, tgt, T_gt, network


def test_the_feature_candidate_recovers_a_pose_no_start_reaches(far_off_sofa):
    src, tgt, T_gt, network = far_off_sofa
    starts = Registrar(
        replace_dotted(NO_TURNS, {'features.enabled': False}), model=network
    ).register(src, tgt)
    found = Registrar(NO_TURNS, model=network).register(src, tgt)
    assert errors(starts.T_coarse, T_gt)[0] == pytest.approx(60.0, abs=1e-3)
    assert errors(starts.T_target_source, T_gt)[0] > 20.0 and not starts.valid
    assert found.candidate == 'features' and found.restarted and found.valid
    rotation, translation = errors(found.T_target_source, T_gt)
    assert rotation < 1.0 and translation < 0.02
    assert found.fitness > starts.fitness + 0.1
    assert found.timings_s['features'] > 0.0


def test_the_feature_candidate_must_win_by_its_margin_within_its_reach(far_off_sofa):
    src, tgt, _, network = far_off_sofa
    for refused in (
        replace_dotted(NO_TURNS, {'starts.margin': 1.0, 'starts.turn_margin': 1.0}),
        replace_dotted(NO_TURNS, {'features.reach_deg': 45.0}),
    ):
        kept = Registrar(refused, model=network).register(src, tgt)
        assert kept.candidate != 'features'
        # A refused candidate leaves the estimate as if it had never been computed.
        alone = Registrar(
            replace_dotted(refused, {'features.enabled': False}), model=network
        ).register(src, tgt)
        np.testing.assert_array_equal(kept.T_target_source, alone.T_target_source)


def test_features_are_computed_once_per_prepared_cloud(far_off_sofa):
    src, tgt, _, network = far_off_sofa
    src, tgt = dataclasses.replace(src), dataclasses.replace(tgt)  # fresh caches
    registrar = Registrar(NO_TURNS, model=network)
    first = registrar.register(src, tgt)
    cached = {name: dict(cloud.cache) for name, cloud in (('src', src), ('tgt', tgt))}
    again = registrar.register(src, tgt)
    radii = len(RegistrarConfig().features.radii_voxels)
    assert stage(first, 'features').ran and stage(again, 'features').ran
    for name, cloud in (('src', src), ('tgt', tgt)):
        # One descriptor set per radius, the same objects the second time (not recomputed).
        assert len(cached[name]) == radii and cached[name].keys() == cloud.cache.keys()
        for key, value in cloud.cache.items():
            assert all(a is b for a, b in zip(value, cached[name][key]))
            assert value[0].shape[0] == cloud.num_dense
    np.testing.assert_array_equal(first.T_target_source, again.T_target_source)


@pytest.mark.parametrize('name', ['features', 'network_turns', 'rescue'])
def test_no_last_candidates_when_the_first_refinement_fits(scan_pair, name):
    source, target, _ = scan_pair
    fits = Registrar(RegistrarConfig(), model=IcpNetwork()).register(source, target)
    assert fits.valid and fits.candidate == 'first' and name not in fits.timings_s
    skipped = stage(fits, name)
    assert (
        not skipped.ran and skipped.candidates == () and 'fallback_below_fitness' in skipped.note
    )


def test_features_of_a_large_frame_use_a_bounded_subset(scan_pair):
    source, _, _ = scan_pair
    registrar = Registrar(
        config_from_dotted({'features.max_points': 500}), model=FixedNetwork(np.eye(4))
    )
    prepared = registrar.prepare(source)
    assert prepared.num_dense > 500
    radius = 6 * prepared.voxel_size_m
    points, features, valid = cloud_features(prepared, radius, registrar.config)
    assert points.shape == (500, 3) and features.shape == (500, 33) and valid.mean() > 0.9
    dense = {tuple(p) for p in prepared.points}
    assert all(tuple(p) in dense for p in points)
    again = cloud_features(prepared, radius, registrar.config)
    assert all(a is b for a, b in zip(again, (points, features, valid)))


# ------------------------------------------------------------------------------------------
# The trace


def stage(registration: Registration, name: str) -> StageTrace:
    """The trace of one stage of ``registration``."""
    (found,) = [s for s in registration.trace if s.name == name]
    return found


def candidate_kinds(registration: Registration) -> list[str]:
    """The kinds of every candidate the stages produced, in order."""
    return [c.kind for s in registration.trace for c in s.candidates]


STAGES = (
    'prepare',
    'network',
    'start',
    'refine',
    'starts',
    'features',
    'network_turns',
    'rescue',
    'validation',
)


def test_the_trace_records_every_stage_and_the_winner(far_off_sofa):
    src, tgt, _, network = far_off_sofa
    registration = Registrar(NO_TURNS, model=network).register(src, tgt)
    assert tuple(s.name for s in registration.trace) == STAGES
    assert all(s.seconds >= 0.0 for s in registration.trace)
    for name in ('prepare', 'network', 'refine'):
        assert stage(registration, name).seconds <= registration.timings_s[name] + 1e-9
    assert stage(registration, 'start').note.startswith('network')
    winners = [(s.name, c.kind) for s in registration.trace for c in s.candidates if c.won]
    assert registration.candidate == 'features' and winners[-1] == ('features', 'features')
    (features,) = stage(registration, 'features').candidates
    assert features.won and features.fitness == pytest.approx(registration.fitness)
    assert features.score <= features.explained <= 1.0
    # Stages turned off say so; the network turns are off in NO_TURNS.
    assert not stage(registration, 'network_turns').ran
    assert 'count is 0' in stage(registration, 'network_turns').note
    text = format_trace(registration)
    assert len(text.splitlines()) == len(STAGES) + len(candidate_kinds(registration)) + 1
    assert 'skipped: network_turns.count is 0' in text and "candidate 'features'" in text


def test_the_trace_of_an_unusable_network_estimate(scan_pair):
    source, target, _ = scan_pair
    broken = Registrar(ONE_START, model=FixedNetwork(np.full((4, 4), np.nan)))
    registration = broken.register(source, target)
    assert [s.name for s in registration.trace] == ['prepare', 'network']
    assert 'non-rigid' in stage(registration, 'network').note
    assert format_trace(registration).splitlines()[-1].endswith(registration.reason)


# ------------------------------------------------------------------------------------------
# Every start scored: the identity and the caller's initial beside the network's estimate


def test_a_network_estimate_never_leaves_a_result_worse_than_the_identity():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    # The pair already aligned as given, and a network 60 deg off: the identity must win.
    aligned = np.concatenate(
        [source[:, :3] @ T_gt[:3, :3].T + T_gt[:3, 3], source[:, 3:] @ T_gt[:3, :3].T], axis=1
    )
    probe = Registrar(NO_STARTS, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(aligned), probe.prepare(target)
    wrong = network_at(probe, src, tgt, transform((60 / np.sqrt(3),) * 3, (0.0, 0.0, 0.0)))
    plain = Registrar(NO_STARTS, model=wrong).register(src, tgt)
    scored = Registrar(replace_dotted(NO_STARTS, {'refine.all_starts': True}), model=wrong)
    result = scored.register(src, tgt)
    assert errors(plain.T_target_source, np.eye(4))[0] > 20.0
    assert result.start == 'identity' and result.valid
    rotation, translation = errors(result.T_target_source, np.eye(4))
    assert rotation < 1.0 and translation < 0.02
    other = stage(result, 'other_starts')
    assert [c.kind for c in other.candidates] == ['identity'] and other.candidates[0].won
    assert errors(result.T_coarse, np.eye(4))[0] == pytest.approx(60.0, abs=1e-3)


def test_a_broken_network_still_registers_from_the_identity():
    source, _, _ = partial_noisy_pair('sofa', 3)
    registration = Registrar(
        RegistrarConfig(), model=FixedNetwork(np.full((4, 4), np.nan))
    ).register(source, source)
    assert registration.start == 'identity'
    assert np.isfinite(registration.T_target_source).all()
    assert errors(registration.T_target_source, np.eye(4))[0] < 0.5
