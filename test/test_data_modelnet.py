"""ModelNet40 HDF5 layout: paper splits on files written in exactly that layout, and errors."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from ropnet_core.data.modelnet import MODELNET40_SYMMETRIC, ShapeSet, load_split, write_split
from ropnet_core.errors import DatasetError, InputError

MODELNET40_NAMES = [
    'airplane',
    'bathtub',
    'bed',
    'bench',
    'bookshelf',
    'bottle',
    'bowl',
    'car',
    'chair',
    'cone',
    'cup',
    'curtain',
    'desk',
    'door',
    'dresser',
    'flower_pot',
    'glass_box',
    'guitar',
    'keyboard',
    'lamp',
    'laptop',
    'mantel',
    'monitor',
    'night_stand',
    'person',
    'piano',
    'plant',
    'radio',
    'range_hood',
    'sink',
    'sofa',
    'stairs',
    'stool',
    'table',
    'tent',
    'toilet',
    'tv_stand',
    'vase',
    'wardrobe',
    'xbox',
]
POINTS = 32  # per shape; the loader does not insist on ModelNet40's 2048


def shapes_for(labels: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(len(labels), POINTS, 3)).astype(np.float32)
    normals = rng.normal(size=(len(labels), POINTS, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    # Tag every shape with its label, to check which shape came back where.
    points[:, 0, 0] = labels
    return points, normals.astype(np.float32)


def write_official_shard(path: Path, labels: np.ndarray, seed: int) -> None:
    """A shard as the official archive has it: uint8 labels of shape (N, 1), extra datasets."""
    points, normals = shapes_for(labels, seed)
    with h5py.File(path, 'w') as h5:
        h5.create_dataset('data', data=points)
        h5.create_dataset('normal', data=normals)
        h5.create_dataset('label', data=labels[:, None].astype(np.uint8))
        h5.create_dataset('faceId', data=np.zeros((len(labels), POINTS), dtype=np.int32))


@pytest.fixture()
def modelnet(tmp_path: Path) -> Path:
    """A miniature modelnet40_ply_hdf5_2048 folder: two train shards, one test shard."""
    root = tmp_path / 'modelnet40_ply_hdf5_2048'
    root.mkdir()
    (root / 'shape_names.txt').write_text('\n'.join(MODELNET40_NAMES) + '\n')
    all_labels = np.arange(40)
    write_official_shard(root / 'ply_data_train0.h5', all_labels[:25], 0)
    write_official_shard(root / 'ply_data_train1.h5', all_labels[25:], 1)
    write_official_shard(root / 'ply_data_test0.h5', np.repeat(all_labels, 2), 2)
    prefix = 'data/modelnet40_ply_hdf5_2048/'
    (root / 'train_files.txt').write_text(
        f'{prefix}ply_data_train0.h5\n{prefix}ply_data_train1.h5\n'
    )
    (root / 'test_files.txt').write_text(f'{prefix}ply_data_test0.h5\n')
    return root


def test_unseen_shapes_total_objects_reads_every_shard_in_order(modelnet: Path) -> None:
    shapes = load_split(modelnet, 'train', 'all', 'TO')
    assert isinstance(shapes, ShapeSet)
    assert len(shapes) == 40
    np.testing.assert_array_equal(shapes.labels, np.arange(40))
    assert shapes.points.shape == (40, POINTS, 3) and shapes.points.dtype == np.float32
    assert shapes.normals.shape == (40, POINTS, 3) and shapes.normals.dtype == np.float32
    np.testing.assert_array_equal(shapes.points[:, 0, 0], np.arange(40))
    assert shapes.names == MODELNET40_NAMES
    symmetric_labels = sorted(MODELNET40_NAMES.index(n) for n in MODELNET40_SYMMETRIC)
    assert list(np.flatnonzero(shapes.symmetric_mask)) == symmetric_labels


def test_unseen_categories_are_the_first_and_last_twenty(modelnet: Path) -> None:
    train = load_split(modelnet, 'train', 'unseen_train', 'TO')
    test = load_split(modelnet, 'test', 'unseen_test', 'TO')
    np.testing.assert_array_equal(train.labels, np.arange(20))
    np.testing.assert_array_equal(np.unique(test.labels), np.arange(20, 40))
    assert len(test) == 40  # two test shapes per category
    assert test.names[test.labels[0]] == 'laptop'


def test_asymmetric_objects_drop_the_eight_symmetric_categories(modelnet: Path) -> None:
    ao = load_split(modelnet, 'test', 'all', 'AO')
    kept = {ao.names[label] for label in ao.labels}
    assert kept.isdisjoint(MODELNET40_SYMMETRIC)
    assert len(kept) == 32 and len(ao) == 64
    assert not ao.symmetric_mask.any()
    unseen_ao = load_split(modelnet, 'test', 'unseen_test', 'AO')
    assert {unseen_ao.names[label] for label in unseen_ao.labels} == (
        set(MODELNET40_NAMES[20:]) - {'tent', 'vase'}
    )
    np.testing.assert_array_equal(unseen_ao.points[:, 0, 0], unseen_ao.labels)


def test_write_split_round_trip_with_shards_and_name_files(tmp_path: Path) -> None:
    names = ['alpha', 'beta', 'gamma', 'delta']
    labels = np.array([0, 1, 2, 3, 3, 2, 1, 0, 1])
    points, normals = shapes_for(labels)
    paths = write_split(tmp_path, 'train', points, normals, labels, names, shard_size=4)
    assert [p.name for p in paths] == [
        'ply_data_train0.h5',
        'ply_data_train1.h5',
        'ply_data_train2.h5',
    ]
    assert (tmp_path / 'train_files.txt').read_text().split() == [p.name for p in paths]
    with h5py.File(paths[0], 'r') as h5:
        assert h5['data'].shape == (4, POINTS, 3) and h5['data'].dtype == np.float32
        assert h5['label'].shape == (4, 1) and h5['label'].dtype == np.uint8
    (tmp_path / 'symmetric_names.txt').write_text('beta\n')
    (tmp_path / 'held_out_names.txt').write_text('alpha\ngamma\n')
    shapes = load_split(tmp_path, 'train', 'all', 'TO')
    np.testing.assert_array_equal(shapes.points, points)
    np.testing.assert_array_equal(shapes.normals, normals)
    np.testing.assert_array_equal(shapes.labels, labels)
    np.testing.assert_array_equal(shapes.symmetric_mask, labels == 1)
    held_out = load_split(tmp_path, 'train', 'unseen_test', 'TO')
    assert set(held_out.labels) == {0, 2}
    seen_ao = load_split(tmp_path, 'train', 'unseen_train', 'AO')
    assert set(seen_ao.labels) == {3}


def test_generic_dataset_defaults_to_halves_and_the_modelnet_symmetric_list(
    tmp_path: Path,
) -> None:
    names = ['bowl', 'chair', 'vase', 'desk', 'gear']
    labels = np.arange(5)
    write_split(tmp_path, 'test', *shapes_for(labels), labels, names)
    shapes = load_split(tmp_path, 'test')
    np.testing.assert_array_equal(shapes.symmetric_mask, [True, False, True, False, False])
    assert list(load_split(tmp_path, 'test', 'unseen_train').labels) == [0, 1]
    assert list(load_split(tmp_path, 'test', 'unseen_test').labels) == [2, 3, 4]


def test_write_split_removes_stale_shards_and_keeps_shape_names_consistent(
    tmp_path: Path,
) -> None:
    labels = np.zeros(6, dtype=np.int64)
    write_split(tmp_path, 'train', *shapes_for(labels), labels, ['only'], shard_size=2)
    assert (tmp_path / 'ply_data_train2.h5').exists()
    write_split(tmp_path, 'train', *shapes_for(labels[:2]), labels[:2], ['only'], shard_size=2)
    assert sorted(p.name for p in tmp_path.glob('*.h5')) == ['ply_data_train0.h5']
    assert len(load_split(tmp_path, 'train')) == 2
    with pytest.raises(DatasetError, match='shape_names.txt: exists with other category names'):
        write_split(tmp_path, 'test', *shapes_for(labels), labels, ['other'])


def test_without_list_file_shards_are_found_in_numeric_order(tmp_path: Path) -> None:
    labels = np.arange(12) % 3
    write_split(tmp_path, 'train', *shapes_for(labels), labels, ['a', 'b', 'c'], shard_size=1)
    (tmp_path / 'train_files.txt').unlink()
    shapes = load_split(tmp_path, 'train')
    np.testing.assert_array_equal(shapes.labels, labels)  # train10 comes after train2


@pytest.mark.parametrize(
    'bad',
    [
        {'points': np.zeros((3, 4, 2))},
        {'normals': np.zeros((3, 4, 3))},
        {'labels': np.array([0, 1, 5])},
        {'labels': np.array([0.0, 1.0, 1.0])},
        {'names': ['a', 'a']},
        {'points': np.full((3, POINTS, 3), np.nan)},
    ],
)
def test_write_split_rejects_bad_arrays(tmp_path: Path, bad: dict) -> None:
    labels = np.array([0, 1, 1])
    points, normals = shapes_for(labels)
    args = {'points': points, 'normals': normals, 'labels': labels, 'names': ['a', 'b']} | bad
    with pytest.raises(InputError):
        write_split(
            tmp_path, 'train', args['points'], args['normals'], args['labels'], args['names']
        )


def test_bad_arguments_raise_input_error(modelnet: Path) -> None:
    with pytest.raises(InputError, match='partition must be one of'):
        load_split(modelnet, 'val')
    with pytest.raises(InputError, match='categories must be one of'):
        load_split(modelnet, 'train', 'unseen')
    with pytest.raises(InputError, match='symmetric must be one of'):
        load_split(modelnet, 'train', 'all', 'SO')


def test_missing_folder_names_or_listed_shard(modelnet: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match='dataset folder does not exist'):
        load_split(tmp_path / 'nowhere', 'train')
    (modelnet / 'ply_data_train1.h5').unlink()
    with pytest.raises(DatasetError, match=r'ply_data_train1\.h5: HDF5 file listed .* not exist'):
        load_split(modelnet, 'train')
    (modelnet / 'shape_names.txt').unlink()
    with pytest.raises(DatasetError, match=r'shape_names\.txt: cannot read names file'):
        load_split(modelnet, 'test')


def test_missing_list_file_and_shards(modelnet: Path) -> None:
    for path in modelnet.glob('ply_data_test*.h5'):
        path.unlink()
    (modelnet / 'test_files.txt').unlink()
    with pytest.raises(DatasetError, match=r'test_files\.txt: missing, and no ply_data_test'):
        load_split(modelnet, 'test')


def rewrite_shard(path: Path, **datasets: np.ndarray) -> None:
    with h5py.File(path, 'w') as h5:
        for key, value in datasets.items():
            h5.create_dataset(key, data=value)


def shard(
    points: tuple = (2, 8, 3),
    normals: tuple | None = (2, 8, 3),
    labels: tuple = (2, 1),
    label: int = 0,
    fill: float = 0.0,
) -> dict[str, np.ndarray]:
    datasets = {
        'data': np.full(points, fill, np.float32),
        'label': np.full(labels, label, np.uint8),
    }
    if normals is not None:
        datasets['normal'] = np.zeros(normals, np.float32)
    return datasets


@pytest.mark.parametrize(
    ('datasets', 'message'),
    [
        (shard(points=(2, 8, 4), normals=(2, 8, 4)), r'data must be \(N, P, 3\), got \(2, 8, 4\)'),
        (shard(normals=(2, 7, 3)), 'normal .* does not match data'),
        (shard(normals=None), r"missing datasets \['normal'\]"),
        (shard(labels=(3, 1)), r'label must be \(2, 1\) or \(2,\)'),
        (shard(label=40), r'labels in \[40, 40\] outside the 40 categories'),
        (shard(fill=np.inf), 'data or normal holds NaN or infinite values'),
    ],
)
def test_malformed_shard_names_the_file(modelnet: Path, datasets: dict, message: str) -> None:
    rewrite_shard(modelnet / 'ply_data_test0.h5', **datasets)
    with pytest.raises(DatasetError, match=rf'ply_data_test0\.h5: {message}'):
        load_split(modelnet, 'test')


def test_shard_that_is_not_hdf5(modelnet: Path) -> None:
    (modelnet / 'ply_data_test0.h5').write_text('not hdf5')
    with pytest.raises(DatasetError, match=r'ply_data_test0\.h5: not a readable HDF5 file'):
        load_split(modelnet, 'test')


def test_unknown_names_in_optional_files(modelnet: Path) -> None:
    (modelnet / 'held_out_names.txt').write_text('laptop\nunicorn\n')
    with pytest.raises(DatasetError, match=r"held_out_names\.txt: names not in .*'unicorn'"):
        load_split(modelnet, 'test', 'unseen_test')
