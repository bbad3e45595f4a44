"""``ropnet-demo``: sequence and pair modes with a randomly initialised compact checkpoint.

The numbers of an untrained network are meaningless; the tests check the plumbing: the table,
the summary, the files, the folder choice, the errors' consistency and the exit codes.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import ropnet_ros.demo as demo_module
from ropnet_core.checkpoint import save_checkpoint
from ropnet_core.config import ModelConfig, PairConfig, TFMRConfig
from ropnet_core.data.pairs import make_pair
from ropnet_core.data.procedural import generate_shape
from ropnet_core.model import ROPNet
from ropnet_ros.demo import (
    TABLE_HEADER,
    fresh_output_dir,
    main,
    pair_demo,
    resolve_checkpoint,
)
from ropnet_ros.trajectory import read_tum

NUM_FRAMES = 3


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A compact ROPNet (96 attention channels) with random weights."""
    torch.manual_seed(0)
    config = ModelConfig(
        tfmr=TFMRConfig(num_neighbors=16, local_channels=(32, 64, 96), attention_channels=96)
    )
    return save_checkpoint(tmp_path_factory.mktemp('weights') / 'compact.pt', ROPNet(config))


def _table_rows(out: str) -> list[list[str]]:
    lines = out.splitlines()
    start = lines.index(TABLE_HEADER) + 1
    rows = []
    for line in lines[start:]:
        fields = line.split()
        if len(fields) != 7 or not fields[0].isdigit():
            break
        rows.append(fields)
    return rows


def test_sequence_demo_prints_the_table_and_writes_a_fresh_folder(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    requested = tmp_path / 'demo'
    requested.mkdir()
    (requested / 'keep.txt').write_text('an earlier run')

    assert (
        main(
            [
                '--checkpoint',
                str(checkpoint),
                '--frames',
                str(NUM_FRAMES),
                '--output',
                str(requested),
                '--seed',
                '1',
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    output = tmp_path / 'demo_2'
    assert f'{requested} exists; writing to {output} instead' in out
    assert (requested / 'keep.txt').read_text() == 'an earlier run'
    assert sorted(p.name for p in requested.iterdir()) == ['keep.txt']

    rows = _table_rows(out)
    assert [int(row[0]) for row in rows] == list(range(NUM_FRAMES))
    assert rows[0][2] == 'first' and rows[0][3:6] == ['-', '-', '-']
    assert all(row[2] in ('ok', 'invalid') for row in rows[1:])
    assert [float(row[1]) for row in rows] == pytest.approx([0.0, 0.1, 0.2])
    # The table's RPE is the replay's: the same pair errors as errors.csv (mm vs m).
    with (output / 'replay' / 'errors.csv').open() as handle:
        errors = list(csv.DictReader(handle))
    for row, line in zip(rows[1:], errors[1:]):
        assert float(row[4]) == pytest.approx(float(line['rpe_translation_m']) * 1e3, abs=0.006)
        assert float(row[5]) == pytest.approx(float(line['rpe_rotation_deg']), abs=6e-4)

    assert f'{NUM_FRAMES} frames:' in out and 'ATE rmse' in out and 'frames/s' in out
    for name in (
        'simulation/bag/metadata.yaml',
        'simulation/ground_truth.tum',
        'replay/bag/metadata.yaml',
        'replay/trajectory.tum',
        'replay/trajectory.png',
        'replay/errors.png',
        'replay/summary.json',
        'replay/parameters.yaml',
    ):
        assert (output / name).is_file(), name
        assert str(output / name.removesuffix('/metadata.yaml')) in out, name
    assert len(read_tum(output / 'replay' / 'trajectory.tum')) == NUM_FRAMES
    summary = json.loads((output / 'replay' / 'summary.json').read_text())
    assert summary['frames'] == NUM_FRAMES
    assert summary['parameters']['checkpoint'] == str(checkpoint)
    assert summary['ground_truth']['matched_frames'] == NUM_FRAMES


def test_missing_packaged_checkpoint_fails_clearly_before_writing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    packaged = tmp_path / 'weights' / 'ropnet_default.pt'
    monkeypatch.setattr(demo_module, 'default_checkpoint_path', lambda: packaged)
    for extra in ([], ['--pair']):
        assert main(['--output', str(tmp_path / 'demo'), *extra]) == 1
        err = capsys.readouterr().err
        assert 'no trained checkpoint is packaged yet' in err
        assert str(packaged) in err and '--checkpoint PATH' in err
    assert not (tmp_path / 'demo').exists()


def test_bad_checkpoints_exit_1_and_write_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / 'missing.pt'
    assert main(['--checkpoint', str(missing), '--output', str(tmp_path / 'demo')]) == 1
    assert f'checkpoint {missing} does not exist' in capsys.readouterr().err
    garbage = tmp_path / 'garbage.pt'
    garbage.write_bytes(b'not a checkpoint')
    assert main(['--checkpoint', str(garbage), '--output', str(tmp_path / 'demo')]) == 1
    assert 'cannot be read' in capsys.readouterr().err
    assert not (tmp_path / 'demo').exists()


def test_pair_mode_prints_the_transform_the_ground_truth_and_the_errors(
    checkpoint: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(['--pair', '--checkpoint', str(checkpoint), '--family', 'chair', '--seed', '4']) == 0
    )
    out = capsys.readouterr().out
    assert 'recovered T_target_source (network only):' in out
    assert 'Error(R)' in out and 'Error(t)' in out

    # The ground truth is the paper's test-time pair of that shape and seed.
    points, normals = generate_shape('chair', 4)
    pair = make_pair(points, normals, PairConfig(), np.random.default_rng([4, 1]), train=False)
    for row in pair.T_gt.astype(np.float64):
        assert '  [' + ' '.join(f'{value:+.4f}' for value in row) + ']' in out

    result = pair_demo(checkpoint, family='chair', seed=4)
    np.testing.assert_allclose(result.T_gt, pair.T_gt, atol=1e-6)
    residual = Rotation.from_matrix(result.T_gt[:3, :3].T @ result.T_pred[:3, :3])
    assert result.error_r_deg == pytest.approx(np.degrees(residual.magnitude()), abs=1e-3)
    translation = result.T_gt[:3, :3].T @ (result.T_pred[:3, 3] - result.T_gt[:3, 3])
    assert result.error_t == pytest.approx(np.linalg.norm(translation), abs=1e-6)
    assert f'Error(R) {result.error_r_deg:.3f} deg' in out


def test_pair_demo_in_a_random_frame_writes_the_overlap_picture(tmp_path: Path) -> None:
    checkpoint = resolve_checkpoint(None)
    figure = tmp_path / 'pair.png'
    assert main(['--pair', '--random-frame', '--family', 'chair', '--figure', str(figure)]) == 0
    assert figure.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    result = pair_demo(checkpoint, family='chair', seed=0, random_frame=True)
    plain = pair_demo(checkpoint, family='chair', seed=0)
    assert result.random_frame and 0.0 <= result.overlap_auc <= 1.0
    # Another world frame, the same relative motion: the ground truth's angle is kept.
    angle = Rotation.from_matrix(result.T_gt[:3, :3]).magnitude()
    assert angle == pytest.approx(Rotation.from_matrix(plain.T_gt[:3, :3]).magnitude(), abs=1e-5)


def test_fresh_output_dir_never_reuses_an_existing_path(tmp_path: Path) -> None:
    requested = tmp_path / 'out'
    assert fresh_output_dir(requested) == requested and requested.is_dir()
    assert fresh_output_dir(requested) == tmp_path / 'out_2'
    (tmp_path / 'out_3').write_text('a file counts too')
    assert fresh_output_dir(requested) == tmp_path / 'out_4'
    assert fresh_output_dir(tmp_path / 'new' / 'nested') == tmp_path / 'new' / 'nested'


def test_arguments_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(['--frames', '1'])
    assert 'needs at least 2 frames' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(['--scene', 'moon'])
    assert "invalid choice: 'moon'" in capsys.readouterr().err
