"""RPMNet's pair protocol, PairDataset determinism, the pairs NPZ file and ropnet-make-pairs."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import linprog
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader

from ropnet_core.config import PairConfig
from ropnet_core.data.modelnet import ShapeSet, load_split
from ropnet_core.data.pairs import (
    Pair,
    PairDataset,
    crop_count,
    load_pairs,
    main,
    make_pair,
    overlap_labels,
    pairs_in_random_frames,
    save_pairs,
)
from ropnet_core.data.procedural import family_names, generate_dataset, generate_shape
from ropnet_core.errors import DatasetError, InputError

CLEAN = PairConfig(noise=False, flip=False)
FAMILIES = family_names()


@pytest.fixture(scope='module')
def shapes() -> ShapeSet:
    """Two shapes of every procedural family."""
    made = [generate_shape(name, seed) for name in FAMILIES for seed in range(2)]
    labels = np.repeat(np.arange(len(FAMILIES)), 2)
    return ShapeSet(
        points=np.stack([m[0] for m in made]),
        normals=np.stack([m[1] for m in made]),
        labels=labels,
        names=FAMILIES,
        symmetric_mask=np.zeros(len(labels), dtype=bool),
    )


def aligned(pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    """Source xyz and normals moved into the target frame by T_gt."""
    rotation, translation = pair.T_gt[:3, :3].astype(np.float64), pair.T_gt[:3, 3]
    return pair.src[:, :3] @ rotation.T + translation, pair.src[:, 3:] @ rotation.T


def test_pair_sizes_and_types(shapes: ShapeSet) -> None:
    pair = make_pair(
        shapes.points[0], shapes.normals[0], PairConfig(), np.random.default_rng(0), train=True
    )
    assert crop_count(PairConfig()) == 717
    assert pair.src.shape == (717, 6) and pair.tgt.shape == (717, 6)
    assert pair.src.dtype == np.float32 and pair.T_gt.dtype == np.float32
    assert pair.T_gt.shape == (4, 4)
    assert pair.overlap_src.shape == (717,) and pair.overlap_src.dtype == bool
    assert pair.overlap_tgt.shape == (717,) and pair.overlap_tgt.dtype == bool
    assert crop_count(dataclasses.replace(PairConfig(), keep_ratio=0.5)) == 512
    assert crop_count(dataclasses.replace(PairConfig(), num_points=100, keep_ratio=1.0)) == 100


def test_ground_truth_maps_source_onto_the_shape_with_its_normals(shapes: ShapeSet) -> None:
    for index in range(0, len(shapes), 5):
        points, normals = shapes.points[index], shapes.normals[index]
        pair = make_pair(points, normals, CLEAN, np.random.default_rng(index), train=False)
        tree = cKDTree(points)
        src_xyz, src_normals = aligned(pair)
        distance, match = tree.query(src_xyz)
        assert distance.max() < 1e-5
        np.testing.assert_allclose(src_normals, normals[match], atol=1e-5)
        distance, match = tree.query(pair.tgt[:, :3])
        assert distance.max() == 0.0
        np.testing.assert_array_equal(pair.tgt[:, 3:], normals[match])
        # Twice sample: the two clouds are independent subsets, not the same points.
        assert len(np.unique(match)) == 717


def test_rotation_angles_and_translations_within_range(shapes: ShapeSet) -> None:
    angles, translations = [], []
    for seed in range(60):
        pair = make_pair(
            shapes.points[seed % len(shapes)],
            shapes.normals[seed % len(shapes)],
            PairConfig(),
            np.random.default_rng(seed),
            train=True,
        )
        rotation = pair.T_gt[:3, :3].astype(np.float64)
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
        np.testing.assert_array_equal(pair.T_gt[3], [0, 0, 0, 1])
        angles.append(Rotation.from_matrix(rotation).as_euler('xyz', degrees=True))
        translations.append(pair.T_gt[:3, 3])
    angles, translations = np.array(angles), np.array(translations)
    assert angles.min() >= -1e-3 and angles.max() <= 45.0 + 1e-3
    assert (angles.max(axis=0) > 35.0).all() and (angles.min(axis=0) < 10.0).all()
    assert np.abs(translations).max() <= 0.5
    assert (translations.max(axis=0) > 0.3).all() and (translations.min(axis=0) < -0.3).all()


def test_crop_keeps_the_points_in_front_of_one_plane(shapes: ShapeSet) -> None:
    points, normals = shapes.points[4][:1024], shapes.normals[4][:1024]
    pair = make_pair(points, normals, CLEAN, np.random.default_rng(1), train=False)
    for cloud in (aligned(pair)[0], pair.tgt[:, :3]):
        kept = cKDTree(cloud).query(points)[0] < 1e-5
        assert kept.sum() == 717  # num_points == P: the subset is the whole shape
        # A plane separates kept from dropped points: max margin m > 0 with |d_i| <= 1.
        inside, outside = points[kept].astype(np.float64), points[~kept].astype(np.float64)
        a_ub = np.block(
            [
                [-inside, np.ones((len(inside), 1)), np.ones((len(inside), 1))],
                [outside, -np.ones((len(outside), 1)), np.ones((len(outside), 1))],
            ]
        )
        result = linprog(
            c=[0, 0, 0, 0, -1],
            A_ub=a_ub,
            b_ub=np.zeros(len(a_ub)),
            bounds=[(-1, 1)] * 3 + [(None, None), (None, 1)],
        )
        assert result.status == 0 and -result.fun > 1e-6


def test_overlap_labels_are_nearest_neighbours_within_threshold(shapes: ShapeSet) -> None:
    fractions = []
    for index in range(len(shapes)):
        pair = make_pair(
            shapes.points[index],
            shapes.normals[index],
            CLEAN,
            np.random.default_rng(index),
            train=False,
        )
        distance = cdist(aligned(pair)[0], pair.tgt[:, :3])
        np.testing.assert_array_equal(pair.overlap_src, distance.min(axis=1) < 0.05)
        np.testing.assert_array_equal(pair.overlap_tgt, distance.min(axis=0) < 0.05)
        fractions.append(pair.overlap_src.mean())
    fractions = np.array(fractions)
    # Two 70 % crops from random directions; measured mean 0.65, range 0.4-1.0.
    assert 0.55 < fractions.mean() < 0.75
    assert fractions.min() > 0.25


def test_noise_is_clipped_gaussian_and_overlap_uses_clean_points(shapes: ShapeSet) -> None:
    noisy_config = dataclasses.replace(CLEAN, noise=True, noise_sigma=0.01, noise_clip=0.02)
    residuals = []
    for index in range(6):
        args = (shapes.points[index], shapes.normals[index])
        clean = make_pair(*args, CLEAN, np.random.default_rng(index), train=False)
        noisy = make_pair(*args, noisy_config, np.random.default_rng(index), train=False)
        np.testing.assert_array_equal(noisy.T_gt, clean.T_gt)
        np.testing.assert_array_equal(noisy.overlap_src, clean.overlap_src)
        np.testing.assert_array_equal(noisy.overlap_tgt, clean.overlap_tgt)
        np.testing.assert_array_equal(noisy.src[:, 3:], clean.src[:, 3:])
        residuals += [noisy.src[:, :3] - clean.src[:, :3], noisy.tgt[:, :3] - clean.tgt[:, :3]]
    residual = np.concatenate(residuals)
    assert np.abs(residual).max() <= 0.02 + 1e-6
    assert np.abs(residual).max() > 0.019
    assert 0.0085 < residual.std() < 0.0105  # clipping at 2 sigma trims the std a little
    np.testing.assert_allclose(residual.mean(axis=0), 0.0, atol=1e-3)


def test_training_flip_mirrors_a_horizontal_axis_of_both_clouds(shapes: ShapeSet) -> None:
    points, normals = shapes.points[6], shapes.normals[6]
    config = dataclasses.replace(CLEAN, flip=True)
    seen = set()
    for seed in range(24):
        pair = make_pair(points, normals, config, np.random.default_rng(seed), train=True)
        src_xyz, src_normals = aligned(pair)
        for axis in (None, 0, 2):
            mirror = np.ones(3) if axis is None else np.where(np.arange(3) == axis, -1.0, 1.0)
            tree = cKDTree(points * mirror)
            distance, match = tree.query(pair.tgt[:, :3])
            if distance.max() < 1e-6:
                seen.add(axis)
                assert tree.query(src_xyz)[0].max() < 1e-5  # the pair stays rigid
                np.testing.assert_allclose(
                    src_normals, (normals * mirror)[tree.query(src_xyz)[1]], atol=1e-5
                )
                np.testing.assert_allclose(pair.tgt[:, 3:], (normals * mirror)[match])
                break
        else:
            pytest.fail(f'seed {seed}: target is neither the shape nor a horizontal mirror')
    assert seen == {None, 0, 2}
    for seed in range(10):
        pair = make_pair(points, normals, config, np.random.default_rng(seed), train=False)
        assert cKDTree(points).query(pair.tgt[:, :3])[0].max() == 0.0  # never at test time


def test_test_pairs_are_deterministic_by_index(shapes: ShapeSet) -> None:
    first = PairDataset(shapes, PairConfig(), train=False, seed=5)
    second = PairDataset(shapes, PairConfig(), train=False, seed=5)
    item = first[3]
    assert set(item) == {'src', 'tgt', 'T_gt', 'overlap_src', 'overlap_tgt', 'label', 'index'}
    assert item['src'].dtype == torch.float32 and item['overlap_src'].dtype == torch.bool
    assert item['label'].item() == shapes.labels[3] and item['index'].item() == 3
    first.set_epoch(4)
    for key, value in second[3].items():
        assert torch.equal(value, item[key]), key
    assert not torch.equal(first[4]['T_gt'], item['T_gt'])
    other_seed = PairDataset(shapes, PairConfig(), train=False, seed=6)
    assert not torch.equal(other_seed[3]['T_gt'], item['T_gt'])


def test_training_pairs_are_fresh_each_epoch_and_reproducible(shapes: ShapeSet) -> None:
    dataset = PairDataset(shapes, PairConfig(), train=True, seed=0)
    epoch0 = dataset[2]
    dataset.set_epoch(1)
    epoch1 = dataset[2]
    assert not torch.equal(epoch0['T_gt'], epoch1['T_gt'])
    dataset.set_epoch(0)
    assert torch.equal(dataset[2]['src'], epoch0['src'])
    test_pair = PairDataset(shapes, PairConfig(), train=False, seed=0)[2]
    assert not torch.equal(test_pair['T_gt'], epoch0['T_gt'])


def test_data_loader_batches_pairs(shapes: ShapeSet) -> None:
    dataset = PairDataset(shapes, PairConfig(), train=True, seed=0, num_pairs=70)
    assert len(dataset) == 70
    assert dataset[len(shapes) + 1]['label'].item() == shapes.labels[1]
    batch = next(iter(DataLoader(dataset, batch_size=8, shuffle=False)))
    assert batch['src'].shape == (8, 717, 6) and batch['T_gt'].shape == (8, 4, 4)
    assert batch['overlap_tgt'].shape == (8, 717)
    with pytest.raises(IndexError):
        dataset.pair(70)


def test_bad_inputs_raise_input_error(shapes: ShapeSet) -> None:
    rng = np.random.default_rng(0)
    points, normals = shapes.points[0], shapes.normals[0]
    with pytest.raises(InputError, match=r'points must be \(P, 3\)'):
        make_pair(points[:, :2], normals, PairConfig(), rng, train=False)
    with pytest.raises(InputError, match='fewer than num_points = 1024'):
        make_pair(points[:1000], normals[:1000], PairConfig(), rng, train=False)
    with pytest.raises(InputError, match='must be finite'):
        make_pair(np.full_like(points, np.nan), normals, PairConfig(), rng, train=False)
    with pytest.raises(InputError, match=r'keep_ratio must lie in \(0, 1\]'):
        make_pair(points, normals, dataclasses.replace(PairConfig(), keep_ratio=0.0), rng, False)
    with pytest.raises(InputError, match='seed must be >= 0'):
        PairDataset(shapes, PairConfig(), train=False, seed=-1)


def random_pairs(count: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    transforms = np.tile(np.eye(4, dtype=np.float32), (count, 1, 1))
    transforms[:, :3, :3] = Rotation.random(count, rng=rng).as_matrix()
    transforms[:, :3, 3] = rng.uniform(-0.5, 0.5, (count, 3))
    return {
        'src': rng.normal(size=(count, 20, 3)).astype(np.float32),
        'tgt': rng.normal(size=(count, 30, 3)).astype(np.float32),
        'T_gt': transforms,
        'src_normals': rng.normal(size=(count, 20, 3)).astype(np.float32),
        'tgt_normals': rng.normal(size=(count, 30, 3)).astype(np.float32),
    }


def test_pairs_file_round_trip(tmp_path: Path) -> None:
    arrays = random_pairs()
    path = save_pairs(tmp_path / 'pairs.npz', **arrays)
    loaded = load_pairs(path)
    assert len(loaded) == 3
    for key, value in arrays.items():
        np.testing.assert_array_equal(getattr(loaded, key), value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['pairs.npz']  # no temporary left
    minimal = load_pairs(save_pairs(tmp_path / 'pairs.npz', arrays['src'], arrays['tgt']))
    assert minimal.T_gt is None and minimal.src_normals is None and minimal.tgt_normals is None
    np.testing.assert_array_equal(minimal.tgt, arrays['tgt'])


@pytest.mark.parametrize(
    ('change', 'message'),
    [
        ({'tgt': None}, 'src and tgt are required'),
        ({'tgt': np.zeros((2, 30, 3), np.float32)}, r'tgt must be \(3, M, 3\)'),
        ({'src': np.zeros((3, 20), np.float32)}, r'src must be \(P, N, 3\)'),
        ({'src_normals': np.zeros((3, 21, 3), np.float32)}, r'src_normals must be \(3, 20, 3\)'),
        ({'T_gt': np.zeros((3, 4, 4), np.float32)}, r'T_gt rows 4 must be \[0, 0, 0, 1\]'),
        (
            {'T_gt': np.tile(np.diag([1.0, 1.0, -1.0, 1.0]), (3, 1, 1))},
            r'T_gt rotations must be orthonormal with det \+1',
        ),
        ({'T_gt': np.tile(np.eye(4), (2, 1, 1))}, r'T_gt must be \(3, 4, 4\)'),
        ({'tgt': np.full((3, 30, 3), np.nan)}, 'tgt holds NaN or infinite values'),
        ({'src': np.zeros((3, 20, 3), np.int64)}, 'src must be a float array'),
    ],
)
def test_malformed_pairs_file_names_the_file(tmp_path: Path, change: dict, message: str) -> None:
    arrays = {k: v for k, v in (random_pairs() | change).items() if v is not None}
    path = tmp_path / 'bad.npz'
    np.savez(path, **arrays)
    with pytest.raises(DatasetError, match=rf'bad\.npz: {message}'):
        load_pairs(path)
    with pytest.raises(InputError, match=rf'out\.npz: {message}'):
        save_pairs(
            tmp_path / 'out.npz',
            arrays.get('src'),
            arrays.get('tgt'),
            arrays.get('T_gt'),
            arrays.get('src_normals'),
            arrays.get('tgt_normals'),
        )
    assert not (tmp_path / 'out.npz').exists()


def test_unreadable_pairs_files(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r'missing\.npz: pairs file does not exist'):
        load_pairs(tmp_path / 'missing.npz')
    (tmp_path / 'text.npz').write_text('not an archive')
    with pytest.raises(DatasetError, match=r'text\.npz: not a readable NPZ file'):
        load_pairs(tmp_path / 'text.npz')
    np.save(tmp_path / 'single.npy', np.zeros((2, 3)))
    with pytest.raises(DatasetError, match=r'single\.npy: holds a single array'):
        load_pairs(tmp_path / 'single.npy')
    bare = random_pairs()
    del bare['tgt']
    np.savez(tmp_path / 'no_tgt.npz', **bare, names=np.array(['a', 'b', 'c']))
    with pytest.raises(
        DatasetError, match=r"no_tgt\.npz: src and tgt are required; missing \['tgt'\]"
    ):
        load_pairs(tmp_path / 'no_tgt.npz')


def test_pairs_files_with_extra_keys_load_and_ignore_them(tmp_path: Path) -> None:
    arrays = random_pairs()
    extras = {
        'names': np.array(['chair_0001', 'lamp_0002', 'cup_0003']),
        'metadata': np.frombuffer(b'{"tool": "elsewhere"}', dtype=np.uint8),
        'R': np.eye(3),
        'scale': np.float64(2.0),
    }
    np.savez(tmp_path / 'extra.npz', **arrays, **extras)
    loaded = load_pairs(tmp_path / 'extra.npz')
    assert len(loaded) == 3
    for key, value in arrays.items():
        np.testing.assert_array_equal(getattr(loaded, key), value)
    assert loaded.overlap_src is None
    # Known keys are still checked, whatever else the file holds.
    np.savez(tmp_path / 'bad.npz', **(arrays | {'T_gt': np.zeros((3, 3, 3))}), **extras)
    with pytest.raises(DatasetError, match=r'bad\.npz: T_gt must be \(3, 4, 4\)'):
        load_pairs(tmp_path / 'bad.npz')
    labels = np.zeros((3, 20), np.int64)
    np.savez(tmp_path / 'labels.npz', **arrays, overlap_src=labels, **extras)
    with pytest.raises(DatasetError, match=r'labels\.npz: overlap_src must be a bool array'):
        load_pairs(tmp_path / 'labels.npz')
    np.savez(tmp_path / 'wide.npz', **arrays, overlap_tgt=np.zeros((3, 31), bool))
    with pytest.raises(DatasetError, match=r'wide\.npz: overlap_tgt must be \(3, 30\)'):
        load_pairs(tmp_path / 'wide.npz')


def test_overlap_labels_round_trip(tmp_path: Path) -> None:
    arrays = random_pairs()
    rng = np.random.default_rng(1)
    overlap_src, overlap_tgt = rng.random((3, 20)) < 0.5, rng.random((3, 30)) < 0.5
    path = save_pairs(
        tmp_path / 'labelled.npz', **arrays, overlap_src=overlap_src, overlap_tgt=overlap_tgt
    )
    loaded = load_pairs(path)
    np.testing.assert_array_equal(loaded.overlap_src, overlap_src)
    np.testing.assert_array_equal(loaded.overlap_tgt, overlap_tgt)


def test_crop_pairs_are_unchanged_by_the_view_mode(shapes: ShapeSet) -> None:
    # A digest of the crop protocol's pairs (paper, training flip, random frame), as made before
    # the view-based partiality existed: the default protocol must not move by one bit.
    digest = hashlib.sha256()
    for k, name in enumerate(FAMILIES[:3]):
        points, normals = generate_shape(name, np.random.default_rng([7, k]))
        for config, train in (
            (PairConfig(), False),
            (PairConfig(noise=False), True),
            (PairConfig(random_frame=True), False),
        ):
            pair = make_pair(points, normals, config, np.random.default_rng([11, k]), train)
            for array in (pair.src, pair.tgt, pair.T_gt, pair.overlap_src, pair.overlap_tgt):
                digest.update(np.ascontiguousarray(array).tobytes())
    assert digest.hexdigest() == (
        '9ac1c2c7a18d0a024adc771aa49a1dac23f199b4d62eb851da223b81246e630e'
    )


def test_overlap_labels_of_a_pair_match_the_protocol(shapes: ShapeSet) -> None:
    pair = PairDataset(shapes, CLEAN, train=False).pair(3)
    overlap_src, overlap_tgt = overlap_labels(pair.src, pair.tgt, pair.T_gt, 0.05)
    # float32 storage of the clouds can move a point across the threshold, rarely.
    assert (overlap_src == pair.overlap_src).mean() > 0.995
    assert (overlap_tgt == pair.overlap_tgt).mean() > 0.995


def test_pairs_in_random_frames(tmp_path: Path) -> None:
    arrays = random_pairs(4)
    pairs = load_pairs(save_pairs(tmp_path / 'p.npz', **arrays))
    moved = pairs_in_random_frames(pairs, seed=5)
    for i in range(4):
        # The ground truth still aligns the clouds exactly as before: same distances.
        distances = [
            cdist(p.src[i] @ p.T_gt[i, :3, :3].T + p.T_gt[i, :3, 3], p.tgt[i])
            for p in (pairs, moved)
        ]
        np.testing.assert_allclose(distances[1], distances[0], atol=1e-4)
        assert not np.allclose(moved.src[i], pairs.src[i])
        np.testing.assert_allclose(
            np.linalg.norm(moved.src_normals[i], axis=1),
            np.linalg.norm(pairs.src_normals[i], axis=1),
            rtol=1e-5,
        )
    # Pair i's frame depends on (seed, i) only: the first two pairs alone get the same frames.
    first_two = dataclasses.replace(
        pairs,
        **{k: getattr(pairs, k)[:2] for k in ('src', 'tgt', 'T_gt', 'src_normals', 'tgt_normals')},
    )
    np.testing.assert_array_equal(pairs_in_random_frames(first_two, seed=5).src, moved.src[:2])
    assert not np.allclose(pairs_in_random_frames(pairs, seed=6).src, moved.src)
    bare = pairs_in_random_frames(dataclasses.replace(pairs, T_gt=None, src_normals=None), 5)
    assert bare.T_gt is None and bare.src_normals is None
    np.testing.assert_array_equal(bare.src, moved.src)


@pytest.fixture(scope='module')
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp('procedural')
    generate_dataset(root, train_per_family=1, test_per_family=1, seed=0)
    return root


def test_make_pairs_cli_writes_the_unseen_category_test_pairs(
    dataset_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    output = tmp_path / 'pairs.npz'
    args = [
        '--dataset',
        str(dataset_dir),
        '--partition',
        'test',
        '--categories',
        'unseen_test',
        '--symmetric',
        'TO',
        '--output',
        str(output),
    ]
    assert main(args) == 0
    assert 'wrote 7 pairs' in capsys.readouterr().out
    pairs = load_pairs(output)
    shapes = load_split(dataset_dir, 'test', 'unseen_test', 'TO')
    expected = PairDataset(shapes, PairConfig(noise=False), train=False, seed=0).pair(2)
    np.testing.assert_array_equal(pairs.src[2], expected.src[:, :3])
    np.testing.assert_array_equal(pairs.tgt_normals[2], expected.tgt[:, 3:])
    np.testing.assert_array_equal(pairs.T_gt[2], expected.T_gt)
    assert main([*args, '--noise', '--count', '10']) == 0
    noisy = load_pairs(output)
    assert len(noisy) == 10
    np.testing.assert_array_equal(noisy.T_gt[2], expected.T_gt)
    assert not np.array_equal(noisy.src[2], expected.src[:, :3])


def test_make_pairs_cli_errors_exit_2(
    dataset_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(['--dataset', str(tmp_path / 'none'), '--output', str(tmp_path / 'p.npz')]) == 2
    assert 'dataset folder does not exist' in capsys.readouterr().err
    args = ['--dataset', str(dataset_dir), '--output', str(tmp_path / 'p.npz')]
    assert main([*args, '--count', '0']) == 2
    assert '--count must be >= 1' in capsys.readouterr().err
    assert main(['--dataset', str(dataset_dir), '--output', str(tmp_path / 'no' / 'p.npz')]) == 2
    assert 'cannot write pairs file' in capsys.readouterr().err


def test_make_pairs_cli_random_frames_and_views(
    dataset_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / 'pairs.npz'
    base = ['--dataset', str(dataset_dir), '--categories', 'unseen_test', '--count', '3']
    assert main([*base, '--output', str(output)]) == 0
    paper = load_pairs(output)
    assert paper.overlap_src is not None and paper.overlap_src.dtype == bool
    assert main([*base, '--random-frame', '--frame-offset', '2', '--output', str(output)]) == 0
    assert 'random frames' in capsys.readouterr().out
    framed = load_pairs(output)
    shapes = load_split(dataset_dir, 'test', 'unseen_test', 'TO')
    config = PairConfig(noise=False, random_frame=True, random_frame_offset=2.0)
    expected = PairDataset(shapes, config, train=False, seed=0).pair(1)
    np.testing.assert_array_equal(framed.src[1], expected.src[:, :3])
    np.testing.assert_array_equal(framed.T_gt[1], expected.T_gt)
    # The same pairs in other frames: same labels, same rotation angle, other coordinates.
    np.testing.assert_array_equal(framed.overlap_src, paper.overlap_src)
    angle = [Rotation.from_matrix(T[:, :3, :3]).magnitude() for T in (paper.T_gt, framed.T_gt)]
    np.testing.assert_allclose(angle[0], angle[1], atol=1e-5)
    assert not np.allclose(framed.src, paper.src)
    assert main([*base, '--partiality', 'view', '--output', str(output)]) == 0
    viewed = load_pairs(output)
    assert viewed.src.shape == paper.src.shape
    assert not np.array_equal(viewed.src, paper.src)
