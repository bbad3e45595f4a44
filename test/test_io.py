"""PLY reading and writing: round trips, headers like the Stanford scans', malformed files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from ropnet_core.errors import DatasetError, InputError
from ropnet_core.io import PlyCloud, read_cloud, read_ply, write_ply

BUNNY_LIKE_HEADER = """ply
format ascii 1.0
obj_info is_cyberware_data 1
obj_info is_mesh 0
obj_info num_cols 4
obj_info num_rows 2
obj_info echo_rgb_offset_x 0.013000
element vertex 3
property float x
property float y
property float z
element range_grid 8
property list uchar int vertex_indices
end_header
"""


def binary_ply(path: Path, order: str, elements: list[tuple[str, str, bytes]]) -> Path:
    """Write a binary PLY: ``elements`` = (declaration lines, name, packed data) in order."""
    fmt = {'<': 'binary_little_endian', '>': 'binary_big_endian'}[order]
    header = f'ply\nformat {fmt} 1.0\ncomment test\n'
    header += ''.join(declaration for declaration, _, _ in elements) + 'end_header\n'
    path.write_bytes(header.encode('ascii') + b''.join(data for _, _, data in elements))
    return path


def vertex_records(order: str, xyz: np.ndarray, intensity: np.ndarray) -> tuple[str, str, bytes]:
    dtype = np.dtype(
        [
            ('x', order + 'f8'),
            ('y', order + 'f8'),
            ('z', order + 'f8'),
            ('intensity', order + 'u2'),
        ]
    )
    records = np.zeros(len(xyz), dtype)
    records['x'], records['y'], records['z'] = xyz.T
    records['intensity'] = intensity
    declaration = (
        f'element vertex {len(xyz)}\nproperty double x\nproperty double y\n'
        'property double z\nproperty ushort intensity\n'
    )
    return declaration, 'vertex', records.tobytes()


def faces(order: str, lists: list[list[int]], count_type: str = 'uchar') -> tuple[str, str, bytes]:
    count_code = {'uchar': 'u1', 'int': 'i4'}[count_type]
    data = b''.join(
        np.array([len(items)], order + count_code).tobytes()
        + np.array(items, order + 'i4').tobytes()
        for items in lists
    )
    declaration = f'element face {len(lists)}\nproperty list {count_type} int vertex_indices\n'
    return declaration, 'face', data


@pytest.fixture
def cloud() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(50, 3))
    return rng.uniform(-2.0, 2.0, (50, 3)), normals / np.linalg.norm(
        normals, axis=1, keepdims=True
    )


# --------------------------------------------------------------------------------------------
# Round trips


def test_write_read_round_trip_float64_is_exact(tmp_path, cloud):
    points, normals = cloud
    path = write_ply(tmp_path / 'c.ply', points, normals, dtype='float64')
    read = read_ply(path)
    assert isinstance(read, PlyCloud) and len(read) == 50
    assert read.points.dtype == np.float64
    np.testing.assert_array_equal(read.points, points)
    np.testing.assert_array_equal(read.normals, normals)
    assert read.extra == {}
    assert path.read_bytes().startswith(b'ply\nformat binary_little_endian 1.0\n')


def test_write_read_round_trip_float32_without_normals(tmp_path, cloud):
    points, _ = cloud
    read = read_ply(write_ply(tmp_path / 'c.ply', points))
    assert read.normals is None
    np.testing.assert_array_equal(read.points, points.astype(np.float32))


def test_write_empty_cloud(tmp_path):
    read = read_ply(write_ply(tmp_path / 'e.ply', np.zeros((0, 3))))
    assert read.points.shape == (0, 3)


@pytest.mark.parametrize('order', ['<', '>'])
def test_binary_both_endians_with_faces_before_and_after(tmp_path, order):
    xyz = np.arange(12, dtype=np.float64).reshape(4, 3) / 7.0
    intensity = np.array([1, 300, 65535, 0])
    # Faces before the vertices have lists of varying length: they must be parsed to skip them.
    before = faces(order, [[0, 1, 2], [], [3, 2, 1, 0], [1]])
    after = faces(order, [[0, 1, 2]] * 3)
    path = binary_ply(
        tmp_path / 'b.ply',
        order,
        [
            (before[0].replace('face', 'edge_list'), 'edge_list', before[2]),
            vertex_records(order, xyz, intensity),
            after,
        ],
    )
    read = read_ply(path)
    np.testing.assert_array_equal(read.points, xyz)
    assert read.normals is None
    assert list(read.extra) == ['intensity']
    assert read.extra['intensity'].dtype == np.uint16
    np.testing.assert_array_equal(read.extra['intensity'], intensity)


def test_binary_uniform_lists_before_vertices(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(5, 3))
    path = binary_ply(
        tmp_path / 'u.ply',
        '<',
        [faces('<', [[0, 1, 2]] * 6, count_type='int'), vertex_records('<', xyz, np.zeros(5))],
    )
    np.testing.assert_array_equal(read_ply(path).points, xyz)


def test_binary_big_endian_written_by_hand_reads_values(tmp_path):
    data = np.array([1.5, -2.0, 3.25], '>f4').tobytes()
    path = tmp_path / 'be.ply'
    path.write_bytes(
        b'ply\r\nformat binary_big_endian 1.0\r\nelement vertex 1\r\n'
        b'property float x\r\nproperty float y\r\nproperty float z\r\n'
        b'end_header\r\n' + data
    )
    np.testing.assert_array_equal(read_ply(path).points, [[1.5, -2.0, 3.25]])


# --------------------------------------------------------------------------------------------
# ASCII


def test_ascii_header_like_the_stanford_bunny(tmp_path):
    body = (
        '-0.06325 0.0359793 0.0420873 \n-0.06275 0.0360343 0.0425949 \n'
        '-0.0645 0.0365101 0.0404362 \n'
    )
    grid = '1 0\n0\n0\n1 1\n0\n0\n1 2\n0\n'
    path = tmp_path / 'bun.ply'
    path.write_text(BUNNY_LIKE_HEADER + body + grid)
    read = read_ply(path)
    np.testing.assert_allclose(
        read.points,
        [
            [-0.06325, 0.0359793, 0.0420873],
            [-0.06275, 0.0360343, 0.0425949],
            [-0.0645, 0.0365101, 0.0404362],
        ],
    )
    assert read.normals is None and read.extra == {}


def test_ascii_normals_colours_and_elements_before_vertices(tmp_path):
    path = tmp_path / 'a.ply'
    path.write_text(
        'ply\nformat ascii 1.0\ncomment made by hand, not by end_header\n'
        'element camera 1\nproperty float px\n'
        'element vertex 2\nproperty float x\nproperty float y\nproperty float z\n'
        'property float nx\nproperty float ny\nproperty float nz\n'
        'property uchar red\n'
        'element face 1\nproperty list uchar int vertex_indices\nend_header\n'
        '7.0\n'
        '1 2 3 0 0 1 255\n4 5 6 1 0 0 7\n'
        '3 0 1 1\n'
    )
    read = read_ply(path)
    np.testing.assert_array_equal(read.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(read.normals, [[0, 0, 1], [1, 0, 0]])
    assert read.extra['red'].dtype == np.uint8
    np.testing.assert_array_equal(read.extra['red'], [255, 7])


def test_ascii_vertex_list_property_is_skipped(tmp_path):
    path = tmp_path / 'l.ply'
    path.write_text(
        'ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n'
        'property list uchar float tags\nproperty float y\nproperty float z\n'
        'end_header\n1 2 9 9 2 3\n4 0 5 6\n'
    )
    read = read_ply(path)
    np.testing.assert_array_equal(read.points, [[1, 2, 3], [4, 5, 6]])
    assert read.extra == {}


def test_real_bunny_scan_when_present():
    folder = os.environ.get('ROPNET_BUNNY_DIR')
    path = Path(folder or '.') / 'bun000.ply'
    if not folder or not path.is_file():
        pytest.skip('set ROPNET_BUNNY_DIR to the Stanford bunny scans to read a real one')
    read = read_ply(path)
    assert read.points.shape == (40256, 3)
    np.testing.assert_allclose(read.points[0], [-0.06325, 0.0359793, 0.0420873])
    assert read.normals is None


# --------------------------------------------------------------------------------------------
# Malformed files


def write_text(tmp_path: Path, text: str) -> Path:
    path = tmp_path / 'bad.ply'
    path.write_text(text)
    return path


XYZ = 'element vertex 2\nproperty float x\nproperty float y\nproperty float z\n'


@pytest.mark.parametrize(
    ('text', 'message'),
    [
        ('plx\nformat ascii 1.0\n' + XYZ + 'end_header\n', 'not a PLY file'),
        ('ply\nformat ascii 1.0\n' + XYZ + '1 2 3\n4 5 6\n', 'no end_header'),
        ('ply\nformat text 1.0\n' + XYZ + 'end_header\n', 'unknown format'),
        ('ply\nformat ascii 2.0\n' + XYZ + 'end_header\n', 'unsupported PLY version'),
        ('ply\n' + XYZ + 'end_header\n1 2 3\n4 5 6\n', 'no format line'),
        ('ply\nformat ascii 1.0\nelement vertex -2\nend_header\n', 'COUNT >= 0'),
        ('ply\nformat ascii 1.0\nproperty float x\n' + XYZ + 'end_header\n', 'before any element'),
        ('ply\nformat ascii 1.0\n' + XYZ + 'property quad w\nend_header\n', 'property TYPE NAME'),
        ('ply\nformat ascii 1.0\n' + XYZ + 'property float x\nend_header\n', 'declared twice'),
        (
            'ply\nformat ascii 1.0\n' + XYZ + 'property list float int l\nend_header\n',
            'integer type',
        ),
        ('ply\nformat ascii 1.0\nwhatever 3\n' + XYZ + 'end_header\n', 'unknown header keyword'),
        ('ply\nformat ascii 1.0\nelement face 0\nend_header\n', 'no vertex element'),
        (
            (
                'ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n'
                'end_header\n1 2\n'
            ),
            'no scalar property z',
        ),
        ('ply\nformat ascii 1.0\n' + XYZ + 'end_header\n1 2 3\n', 'truncated: 2 vertices'),
        ('ply\nformat ascii 1.0\n' + XYZ + 'end_header\n1 2 3\n4 5 oops\n', 'malformed ASCII'),
        ('ply\nformat ascii 1.0\n' + XYZ + 'end_header\n1 2 3 4\n4 5 6 7\n', 'have 4 values'),
    ],
)
def test_malformed_text_files(tmp_path, text, message):
    with pytest.raises(DatasetError, match=message):
        read_ply(write_text(tmp_path, text))


def test_truncated_binary_vertices(tmp_path, cloud):
    path = write_ply(tmp_path / 'c.ply', cloud[0])
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(DatasetError, match="truncated in element 'vertex'"):
        read_ply(path)


def test_truncated_binary_list_element_before_vertices(tmp_path):
    declaration, name, data = faces('<', [[0, 1, 2], [4]])
    path = binary_ply(
        tmp_path / 't.ply',
        '<',
        [(declaration, name, data[:-2]), vertex_records('<', np.zeros((0, 3)), np.zeros(0))],
    )
    with pytest.raises(DatasetError, match="truncated in element 'face'"):
        read_ply(path)


def test_binary_vertex_without_properties_and_empty_elements(tmp_path):
    path = tmp_path / 'np.ply'
    path.write_bytes(b'ply\nformat binary_little_endian 1.0\nelement vertex 3\nend_header\n')
    with pytest.raises(DatasetError, match='no scalar property x, y, z'):
        read_ply(path)
    # An element without properties (count 4) holds no bytes; faces first force the slow path.
    xyz = np.ones((2, 3))
    path = binary_ply(
        tmp_path / 'e.ply',
        '<',
        [
            faces('<', [[1], [2, 3]]),
            ('element marker 4\n', 'marker', b''),
            vertex_records('<', xyz, np.zeros(2)),
        ],
    )
    np.testing.assert_array_equal(read_ply(path).points, xyz)


def test_missing_file_and_binary_garbage(tmp_path):
    with pytest.raises(DatasetError, match='does not exist'):
        read_ply(tmp_path / 'absent.ply')
    path = tmp_path / 'garbage.ply'
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(DatasetError, match='not a PLY file'):
        read_ply(path)


def test_write_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match=r'points must be \(N, 3\)'):
        write_ply(tmp_path / 'x.ply', np.zeros((4, 2)))
    with pytest.raises(InputError, match='must match points'):
        write_ply(tmp_path / 'x.ply', np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError, match='numeric'):
        write_ply(tmp_path / 'x.ply', np.array([['a', 'b', 'c']]))
    with pytest.raises(InputError, match='dtype must be'):
        write_ply(tmp_path / 'x.ply', np.zeros((4, 3)), dtype='float16')
    with pytest.raises(DatasetError, match='cannot write PLY file'):
        write_ply(tmp_path / 'no' / 'such' / 'x.ply', np.zeros((4, 3)))
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------------------------
# PCD, NPY and XYZ through read_cloud


def pcd_header(fields: str, size: str, type_: str, count: str, points: int, data: str) -> str:
    return (
        '# .PCD v0.7 - Point Cloud Data file format\n'
        f'VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n'
        f'WIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n'
    )


@pytest.mark.parametrize('encoding', ['ascii', 'binary', 'binary_compressed'])
def test_pcd_written_by_pypcd4_in_every_encoding(tmp_path, encoding):
    from pypcd4 import Encoding, PointCloud

    cloud = np.random.default_rng(2).normal(size=(30, 7)).astype(np.float32)
    names = ('x', 'y', 'z', 'intensity', 'normal_x', 'normal_y', 'normal_z')
    path = tmp_path / f'{encoding}.pcd'
    PointCloud.from_points(cloud, names, [np.float32] * 7).save(path, Encoding(encoding))
    back = read_cloud(path)
    np.testing.assert_allclose(back, cloud[:, [0, 1, 2, 4, 5, 6]], atol=1e-6)


def test_ascii_pcd_with_extra_fields_tabs_and_trailing_spaces(tmp_path):
    text = pcd_header('x y z rgb label', '4 4 4 4 4', 'F F F F U', '1 1 1 1 1', 3, 'ascii')
    text += '1 2 3 4.2e+06 7 \n4\t5  6 0 1\n nan nan nan 0 0\n'
    path = tmp_path / 'scan.pcd'
    path.write_text(text)
    back = read_cloud(path)
    np.testing.assert_array_equal(back[:2], [[1, 2, 3], [4, 5, 6]])
    assert back.shape == (3, 3) and np.isnan(back[2]).all()


def test_binary_pcd_with_a_multi_count_field_and_doubles(tmp_path):
    records = np.zeros(4, [('x', '<f8'), ('y', '<f8'), ('z', '<f8'), ('h', '<f4', (3,))])
    records['x'], records['y'], records['z'] = np.arange(4), 2 * np.arange(4), -np.arange(4)
    header = pcd_header('x y z h', '8 8 8 4', 'F F F F', '1 1 1 3', 4, 'binary')
    path = tmp_path / 'doubles.pcd'
    path.write_bytes(header.encode('ascii') + records.tobytes())
    back = read_cloud(path)
    np.testing.assert_array_equal(back, np.stack([records['x'], records['y'], records['z']], 1))


@pytest.mark.parametrize(
    ('body', 'message'),
    [
        (pcd_header('x y', '4 4', 'F F', '1 1', 1, 'ascii') + '1 2\n', 'no field z'),
        (pcd_header('x y z', '4 4', 'F F F', '1 1 1', 1, 'ascii') + '1 2 3\n', 'differ in length'),
        (pcd_header('x y z', '4 4 3', 'F F F', '1 1 1', 1, 'ascii') + '1 2 3\n', 'TYPE / SIZE'),
        (pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 3, 'ascii') + '1 2 3\n', 'declares 3'),
        (pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 1, 'ascii') + '1 2\n', 'have 2 values'),
        (pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 1, 'ascii') + '1 b 3\n', 'malformed'),
        (pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 2, 'binary') + 'x' * 20, 'truncated'),
        (pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 2, 'binary_compressed'), 'decode'),
        (
            pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 2, 'binary_compressed') + '\0' * 30,
            'decode',
        ),
        (pcd_header('x y z', '4 4 4', 'F F F', '1 1 1', 1, 'fancy'), 'malformed PCD header'),
        ('VERSION 0.7\nFIELDS x y z\n', 'no DATA line'),
        ('ply\nformat ascii 1.0\n', 'not a PCD file'),
    ],
)
def test_malformed_pcd_files(tmp_path, body, message):
    path = tmp_path / 'bad.pcd'
    path.write_bytes(body.encode('latin-1'))
    with pytest.raises(DatasetError, match=message) as error:
        read_cloud(path)
    assert '\n' not in str(error.value) and str(path) in str(error.value)


def test_npy_and_xyz_refuse_what_is_not_a_table_of_numbers(tmp_path):
    np.save(tmp_path / 'names.npy', np.array([['a', 'b', 'c']]))
    with pytest.raises(DatasetError, match='real numbers'):
        read_cloud(tmp_path / 'names.npy')
    np.save(tmp_path / 'objects.npy', np.array([[1, None, 3]], dtype=object))
    with pytest.raises(DatasetError, match='not a readable NPY'):
        read_cloud(tmp_path / 'objects.npy')
    (tmp_path / 'latin.xyz').write_bytes(b'1 2 3\n\xe9\n')
    with pytest.raises(DatasetError, match='not ASCII'):
        read_cloud(tmp_path / 'latin.xyz')
    (tmp_path / 'comments.xyz').write_text('# x y z\n1 2 3 # first\n\n4 5 6\n')
    np.testing.assert_array_equal(read_cloud(tmp_path / 'comments.xyz'), [[1, 2, 3], [4, 5, 6]])


def _folder(tmp_path: Path) -> Path:
    folder = tmp_path / 'folder.xyz'
    folder.mkdir()
    return folder


def test_read_cloud_missing_folder_and_unknown_extension(tmp_path):
    with pytest.raises(DatasetError, match='does not exist'):
        read_cloud(tmp_path / 'absent.pcd')
    with pytest.raises(DatasetError, match='not a regular file'):
        read_cloud(_folder(tmp_path))
    with pytest.raises(InputError, match='unknown point cloud extension'):
        read_cloud(tmp_path / 'cloud.las')
