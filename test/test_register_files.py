"""ropnet-register: a known motion recovered from two files, every format, bad inputs refused."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ropnet_core.errors import InputError
from ropnet_core.io import CLOUD_SUFFIXES, read_cloud, write_cloud
from ropnet_core.register_files import aligned_cloud, main

STAGES = ('prepare', 'network', 'refine', 'validation')


def known_motion() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [10, -15, 25], degrees=True).as_matrix()
    T[:3, 3] = [0.3, -0.2, 0.1]
    return T


def anisotropic_cloud(n: int = 1500) -> np.ndarray:
    """Three distinct spreads, so that no turn of the cloud looks like another."""
    return np.random.default_rng(0).normal(size=(n, 3)) * (1.0, 0.6, 0.3)


def run(argv: list[str]) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``ropnet-register argv``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(argv)
    return status, out.getvalue(), err.getvalue()


@pytest.fixture(scope='module')
def registered(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One run of the packaged network with every output: source PLY, target PCD."""
    folder = tmp_path_factory.mktemp('register')
    T_gt = known_motion()
    source = anisotropic_cloud()
    source_path = write_cloud(folder / 'source.ply', source)
    target_path = write_cloud(folder / 'target.pcd', aligned_cloud(source, T_gt))
    outputs = {
        'output': folder / 'aligned.xyz',
        'figure': folder / 'overlap.png',
        'json': folder / 'result.json',
    }
    argv = [str(source_path), str(target_path), '--explain', '--set', 'refine.max_iters=20']
    for option, path in outputs.items():
        argv += [f'--{option}', str(path)]
    status, stdout, stderr = run(argv)
    return {
        'status': status,
        'stdout': stdout,
        'stderr': stderr,
        'T_gt': T_gt,
        'source': source,
        **outputs,
    }


def test_a_known_transform_is_recovered_from_two_files(registered) -> None:
    assert registered['status'] == 0, registered['stderr']
    record = json.loads(registered['json'].read_text())
    T = np.asarray(record['T_target_source'])
    T_gt = registered['T_gt']
    angle = Rotation.from_matrix(T[:3, :3] @ T_gt[:3, :3].T).magnitude()
    assert np.degrees(angle) < 0.5
    assert np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) < 0.01
    assert record['valid'] is True and record['reason'] == ''
    assert record['fitness'] > 0.9
    assert 0.0 <= record['quality'] <= 1.0
    stdout = registered['stdout']
    assert f'quality      {record["quality"]:.3f}' in stdout
    assert 'T_target_source' in stdout and 'valid        yes' in stdout
    assert f'{T[0, 3]:12.6f}' in stdout and 'inlier RMSE' in stdout


def test_output_is_the_source_moved_into_the_target_frame(registered) -> None:
    aligned = read_cloud(registered['output'])
    expected = aligned_cloud(registered['source'], registered['T_gt'])
    assert aligned.shape == expected.shape
    assert np.abs(aligned - expected).max() < 0.02


def test_explain_prints_the_stage_names_and_the_figure_is_a_png(registered) -> None:
    lines = registered['stdout'].splitlines()
    for stage in STAGES:
        assert any(line.startswith(stage) for line in lines), stage
    assert registered['figure'].read_bytes().startswith(b'\x89PNG\r\n\x1a\n')


@pytest.mark.parametrize('suffix', CLOUD_SUFFIXES)
@pytest.mark.parametrize('columns', [3, 6])
def test_each_format_round_trips(tmp_path, suffix, columns) -> None:
    cloud = np.random.default_rng(1).normal(size=(40, columns))
    path = write_cloud(tmp_path / f'cloud{suffix}', cloud)
    back = read_cloud(path)
    assert back.shape == cloud.shape and back.dtype == np.float64
    tolerance = 0.0 if suffix == '.npy' else 1e-6
    np.testing.assert_allclose(back, cloud, atol=tolerance, rtol=0)
    upper = write_cloud(tmp_path / f'CLOUD{suffix.upper()}', cloud)
    np.testing.assert_allclose(read_cloud(upper), back, atol=tolerance, rtol=0)


def test_aligned_cloud_turns_normals_and_moves_points() -> None:
    T = known_motion()
    cloud = np.hstack([np.eye(3), np.eye(3)])
    moved = aligned_cloud(cloud, T)
    np.testing.assert_allclose(moved[:, :3], np.eye(3) @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_allclose(moved[:, 3:], T[:3, :3].T)


def write_npy(path: Path, array: np.ndarray) -> Path:
    np.save(path, array)
    return path


def write_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


GOOD = anisotropic_cloud(200)
BAD_INPUTS = {
    'missing file': (lambda d: d / 'absent.ply', 'does not exist'),
    'unknown extension': (lambda d: write_text(d / 'cloud.txt', '1 2 3\n'), 'unknown point cloud'),
    'wrong shape': (
        lambda d: write_npy(d / 'four.npy', np.zeros((50, 4))),
        r'\(N, 3\) or \(N, 6\)',
    ),
    'one dimension': (lambda d: write_npy(d / 'flat.npy', np.zeros(150)), r'\(N, 3\) or \(N, 6\)'),
    'NaN only': (
        lambda d: write_npy(d / 'nan.npy', np.full((100, 3), np.nan)),
        'no finite point',
    ),
    'too few points': (lambda d: write_npy(d / 'few.npy', GOOD[:10]), 'has 10 finite points'),
    'empty file': (lambda d: write_text(d / 'empty.xyz', ''), 'has 0 finite points'),
    'ragged text': (lambda d: write_text(d / 'ragged.xyz', '1 2 3\n4 5\n'), 'malformed XYZ'),
    'four text columns': (
        lambda d: write_text(d / 'wide.xyz', '1 2 3 4\n' * 50),
        '3 or 6 values',
    ),
    'not a PCD': (lambda d: write_text(d / 'bad.pcd', 'hello\nworld\n'), 'not a PCD file'),
    'not a PLY': (lambda d: write_text(d / 'bad.ply', 'hello\n'), 'not a PLY file'),
}


@pytest.mark.parametrize('case', sorted(BAD_INPUTS))
@pytest.mark.parametrize('role', ['source', 'target'])
def test_bad_inputs_fail_with_one_line_and_write_nothing(tmp_path, case, role) -> None:
    make, message = BAD_INPUTS[case]
    good = write_cloud(tmp_path / 'good.npy', GOOD)
    bad = make(tmp_path)
    output = tmp_path / 'out' / 'aligned.ply'
    output.parent.mkdir()
    pair = [bad, good] if role == 'source' else [good, bad]
    status, stdout, stderr = run([*map(str, pair), '--output', str(output)])
    assert status == 1
    assert stdout == ''
    assert stderr.count('\n') == 1 and stderr.startswith('ropnet-register: error: ')
    assert re.search(message, stderr), stderr
    assert list(output.parent.iterdir()) == []


def test_a_cloud_the_registrar_refuses_is_named(tmp_path) -> None:
    line = np.linspace(0.0, 1.0, 200)[:, None] * np.array([[1.0, 2.0, 3.0]])
    source = write_cloud(tmp_path / 'line.xyz', line)
    target = write_cloud(tmp_path / 'good.npy', GOOD)
    status, _, stderr = run([str(source), str(target)])
    assert status == 1
    assert f'{source}: the source cannot be registered' in stderr and 'collinear' in stderr


@pytest.mark.parametrize('option', ['--output', '--json'])
@pytest.mark.parametrize('which', ['source', 'target', 'source by another name'])
def test_outputs_refuse_to_overwrite_an_input(tmp_path, option, which) -> None:
    source = write_cloud(tmp_path / 'a.xyz', GOOD)
    target = write_cloud(tmp_path / 'b.xyz', GOOD)
    (tmp_path / 'sub').mkdir()
    before = source.read_bytes(), target.read_bytes()
    output = {
        'source': source,
        'target': target,
        'source by another name': tmp_path / 'sub' / '..' / 'a.xyz',
    }[which]
    status, stdout, stderr = run([str(source), str(target), option, str(output)])
    assert status == 1 and stdout == ''
    assert 'refusing to overwrite an input' in stderr
    assert (source.read_bytes(), target.read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a.xyz', 'b.xyz', 'sub']


@pytest.mark.parametrize(
    ('options', 'message'),
    [
        (['--set', 'refine.no_such_field=3'], 'no_such_field'),
        (['--set', 'refine.max_iters=-4'], 'max_iters'),
        (['--output', 'aligned.obj'], 'unknown point cloud extension'),
        (['--output', 'missing_folder/aligned.ply'], 'does not exist'),
        (['--figure', 'overlap.jpg'], 'PNG'),
        (['--output', 'same.ply', '--json', 'same.ply'], 'same file'),
        (['--checkpoint', 'no_such.pt'], 'no_such.pt'),
    ],
)
def test_bad_options_are_errors(tmp_path, monkeypatch, options, message) -> None:
    monkeypatch.chdir(tmp_path)
    write_cloud(tmp_path / 'a.npy', GOOD)
    write_cloud(tmp_path / 'b.npy', GOOD)
    status, stdout, stderr = run(['a.npy', 'b.npy', *options])
    assert status == 1, stdout
    assert message in stderr and stderr.count('\n') == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a.npy', 'b.npy']


@pytest.mark.parametrize('item', ['refine.max_iters', '=3', 'refine.max_iters=[1'])
def test_malformed_set_is_a_usage_error(tmp_path, item, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / 'a.npy'), str(tmp_path / 'b.npy'), '--set', item])
    assert exit_info.value.code == 2
    assert '--set' in capsys.readouterr().err


def test_write_cloud_refuses_bad_arrays(tmp_path) -> None:
    with pytest.raises(InputError, match=r'\(N, 3\) or \(N, 6\)'):
        write_cloud(tmp_path / 'a.ply', np.zeros((5, 4)))
    with pytest.raises(InputError, match='unknown point cloud extension'):
        write_cloud(tmp_path / 'a.las', np.zeros((5, 3)))
