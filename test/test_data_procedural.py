"""Procedural shapes: family coverage, closed outward meshes, determinism, the dataset and CLI."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ropnet_core.data import procedural
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.procedural import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    Mesh,
    build_mesh,
    default_dataset_dir,
    ensure_dataset,
    family_names,
    generate_dataset,
    generate_shape,
    main,
    sample_surface,
)
from ropnet_core.data.shapes import primitives
from ropnet_core.errors import DatasetError, InputError

FAMILY_NAMES = family_names()


def test_at_least_twenty_families_of_mixed_kinds() -> None:
    assert len(FAMILIES) >= 20
    assert len(set(FAMILY_NAMES)) == len(FAMILY_NAMES)
    kinds = {family.kind for family in FAMILIES}
    assert {'union', 'furniture', 'revolution', 'extrusion', 'surface', 'thin'} <= kinds


def test_revolution_families_and_only_they_are_tagged_symmetric() -> None:
    for family in FAMILIES:
        assert family.symmetric == (family.kind == 'revolution'), family.name
    assert {'vase', 'bottle', 'bowl', 'cup'} <= {f.name for f in FAMILIES if f.symmetric}


def test_held_out_families_are_a_quarter_of_mixed_kinds() -> None:
    assert set(HELD_OUT_FAMILIES) <= set(FAMILY_NAMES)
    assert 0.2 <= len(HELD_OUT_FAMILIES) / len(FAMILIES) <= 0.3
    held_out = [f for f in FAMILIES if f.name in HELD_OUT_FAMILIES]
    assert len({f.kind for f in held_out}) >= 4
    assert any(f.symmetric for f in held_out) and not all(f.symmetric for f in held_out)


@pytest.mark.parametrize('family', FAMILY_NAMES)
def test_every_family_gives_unit_sphere_points_with_unit_outward_normals(family: str) -> None:
    for seed in range(3):
        points, normals = generate_shape(family, seed)
        assert points.shape == (2048, 3) and points.dtype == np.float32
        assert normals.shape == (2048, 3) and normals.dtype == np.float32
        assert np.isfinite(points).all() and np.isfinite(normals).all()
        np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(points, axis=1).max(), 1.0, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
        # Divergence theorem: mean(n . p) * area / 3 is the enclosed volume, > 0 when outward.
        assert np.einsum('ij,ij->i', points, normals).mean() > 0.0


def closed_components_volumes(mesh: Mesh) -> np.ndarray:
    """Signed volume of every connected part; asserts every part is closed and consistent."""
    faces, count = mesh.faces, len(mesh.vertices)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    forward = edges[:, 0] * count + edges[:, 1]
    backward = edges[:, 1] * count + edges[:, 0]
    # Closed and consistently wound: each directed edge once, and its reverse present.
    assert len(np.unique(forward)) == len(forward)
    assert np.isin(backward, forward).all()
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
    _, part = connected_components(graph, directed=False)
    corners = mesh.vertices[faces]
    volume = np.einsum('ij,ij->i', corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6.0
    return np.bincount(part[faces[:, 0]], volume)[np.unique(part[faces[:, 0]])]


@pytest.mark.parametrize('family', FAMILY_NAMES)
def test_every_family_builds_closed_meshes_wound_outwards(family: str) -> None:
    for seed in range(5):
        volumes = closed_components_volumes(build_mesh(family, seed))
        assert (volumes > 0.0).all(), (seed, volumes)


def test_symmetric_families_are_invariant_under_rotation_about_up() -> None:
    turn = Rotation.from_euler('y', 37.0, degrees=True).as_matrix()

    def mismatch(family: str, seed: int) -> float:
        points, _ = generate_shape(family, seed, num_points=4096)
        distance, _ = cKDTree(points).query(points @ turn.T)
        return float(np.percentile(distance, 95))

    for family in FAMILIES:
        spread = np.mean([mismatch(family.name, seed) for seed in range(2)])
        if family.symmetric:
            assert spread < 0.07, family.name
        else:
            assert spread > 0.1, family.name


def test_same_seed_same_shape_and_other_seed_other_shape() -> None:
    for family in FAMILY_NAMES:
        a_points, a_normals = generate_shape(family, 7)
        b_points, b_normals = generate_shape(family, 7)
        np.testing.assert_array_equal(a_points, b_points)
        np.testing.assert_array_equal(a_normals, b_normals)
        assert not np.allclose(a_points, generate_shape(family, 8)[0])


def test_sampling_is_area_weighted_with_face_normals() -> None:
    box = primitives.box((0.0, 0.0, 0.0), (2.0, 1.0, 1.0))  # faces of area 2, 2, 2, 2, 1, 1
    points, normals = sample_surface(box, 20000, np.random.default_rng(0))
    axis = np.abs(normals).argmax(axis=1)
    np.testing.assert_allclose(np.bincount(axis, minlength=3) / 20000, [0.2, 0.4, 0.4], atol=0.02)
    np.testing.assert_allclose(np.abs(normals).max(axis=1), 1.0)
    # Convex and centred: every outward normal points away from the centre.
    assert (np.einsum('ij,ij->i', points, normals) > 0).all()
    np.testing.assert_allclose(np.abs(points).max(axis=0), [1.0, 0.5, 0.5], atol=1e-9)


def test_unknown_family_is_an_input_error() -> None:
    with pytest.raises(InputError, match="unknown shape family 'teapot'"):
        generate_shape('teapot', 0)


def test_generation_is_faster_than_fifty_shapes_per_second() -> None:
    start = time.perf_counter()
    for family in FAMILY_NAMES:
        for seed in range(2):
            generate_shape(family, seed)
    rate = 2 * len(FAMILY_NAMES) / (time.perf_counter() - start)
    assert rate > 50.0, f'{rate:.0f} shapes/s'


@pytest.fixture(scope='module')
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp('procedural')
    summary = generate_dataset(root, train_per_family=2, test_per_family=1, seed=3)
    assert summary.train_shapes == 2 * (len(FAMILIES) - len(HELD_OUT_FAMILIES))
    assert summary.test_shapes == len(FAMILIES)
    return root


def test_dataset_is_in_the_modelnet_layout_with_held_out_categories_only_in_test(
    small_dataset: Path,
) -> None:
    train = load_split(small_dataset, 'train')
    test = load_split(small_dataset, 'test')
    assert train.names == FAMILY_NAMES and train.points.shape[1:] == (2048, 3)
    held_out = {FAMILY_NAMES.index(name) for name in HELD_OUT_FAMILIES}
    assert held_out.isdisjoint(train.labels)
    assert set(test.labels) == set(range(len(FAMILIES)))
    assert set(load_split(small_dataset, 'test', 'unseen_test').labels) == held_out
    assert set(load_split(small_dataset, 'train', 'unseen_train').labels) == set(train.labels)
    ao = load_split(small_dataset, 'test', 'all', 'AO')
    assert not any(FAMILIES[label].symmetric for label in ao.labels)
    np.testing.assert_array_equal(
        test.symmetric_mask, [FAMILIES[label].symmetric for label in test.labels]
    )
    metadata = json.loads((small_dataset / 'procedural.json').read_text())
    assert metadata['seed'] == 3 and metadata['held_out'] == list(HELD_OUT_FAMILIES)


def test_dataset_shapes_are_the_seeded_shapes(small_dataset: Path, tmp_path: Path) -> None:
    again = generate_dataset(tmp_path, train_per_family=2, test_per_family=1, seed=3)
    first, second = load_split(small_dataset, 'test'), load_split(again.root, 'test')
    np.testing.assert_array_equal(first.points, second.points)
    np.testing.assert_array_equal(first.labels, second.labels)


def test_cli_writes_dataset_and_refuses_a_non_empty_folder(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    output = tmp_path / 'out'
    args = [
        '--output',
        str(output),
        '--train-per-family',
        '1',
        '--test-per-family',
        '1',
        '--no-progress',
    ]
    assert main(args) == 0
    assert 'shapes/s' in capsys.readouterr().out
    assert len(load_split(output, 'train')) == len(FAMILIES) - len(HELD_OUT_FAMILIES)
    assert main(args) == 2
    assert 'not empty (use --overwrite' in capsys.readouterr().err
    (output / 'notes.txt').write_text('kept')
    assert main([*args, '--overwrite', '--seed', '1']) == 0
    assert (output / 'notes.txt').read_text() == 'kept'
    assert json.loads((output / 'procedural.json').read_text())['seed'] == 1


def test_default_dataset_dir_honours_ropnet_data(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
) -> None:
    monkeypatch.delenv('ROPNET_DATA', raising=False)
    monkeypatch.setenv('HOME', str(tmp_path))
    assert default_dataset_dir() == tmp_path / '.cache' / 'ropnet' / 'procedural'
    monkeypatch.setenv('ROPNET_DATA', str(tmp_path / 'mine'))
    assert default_dataset_dir() == tmp_path / 'mine'


def test_ensure_dataset_generates_once(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv('ROPNET_DATA', str(tmp_path / 'data'))
    root = ensure_dataset(train_per_family=1, test_per_family=1)
    assert root == tmp_path / 'data'
    assert len(load_split(root, 'test')) == len(FAMILIES)
    assert [p.name for p in tmp_path.iterdir()] == ['data']  # no staging folder left

    def fail(*args: object, **kwargs: object) -> None:
        raise AssertionError('regenerated an existing dataset')

    monkeypatch.setattr(procedural, 'generate_dataset', fail)
    assert ensure_dataset() == root


def test_ensure_dataset_refuses_an_unrelated_folder(tmp_path: Path) -> None:
    (tmp_path / 'other.txt').write_text('x')
    with pytest.raises(DatasetError, match='not a complete procedural dataset'):
        ensure_dataset(tmp_path)


def test_extrusion_refuses_a_polygon_its_caps_would_fold() -> None:
    # No point sees all of a U shape; an L shape is star-shaped about its corner square.
    u_shape = [(0, 0), (3, 0), (3, 2), (2, 2), (2, 1), (1, 1), (1, 2), (0, 2)]
    with pytest.raises(InputError, match='not star-shaped'):
        primitives.extrude(u_shape, 0.0, 1.0, centre=(1.5, 0.5))
    l_shape = [(0, 0), (3, 0), (3, 1), (1, 1), (1, 2), (0, 2)]
    with pytest.raises(InputError, match='not star-shaped'):
        primitives.extrude(l_shape, 0.0, 1.0, centre=(2.5, 0.5))
    prism = primitives.extrude(l_shape, 0.0, 1.0, centre=(0.5, 0.5))
    np.testing.assert_allclose(closed_components_volumes(prism), [4.0])
