"""ropnet-eval: predictions file, the paper's metrics against hand computation, clear failures."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from tiny_training import TINY, TINY_MODEL

from ropnet_core.checkpoint import save_checkpoint
from ropnet_core.data.modelnet import load_split
from ropnet_core.data.pairs import PairDataset, load_pairs, pairs_in_random_frames, save_pairs
from ropnet_core.errors import InputError
from ropnet_core.evaluate import format_table, main, split_dataset, summarise_by_category
from ropnet_core.inference import Predictions, summarise_predictions
from ropnet_core.metrics import overlap_roc_auc
from ropnet_core.model import ROPNet


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp('ckpt') / 'tiny.pt', ROPNet(TINY_MODEL))


@pytest.fixture(scope='module')
def pairs_file(tmp_path_factory: pytest.TempPathFactory, dataset: Path) -> Path:
    shapes = load_split(dataset, 'test')
    pairs = [PairDataset(shapes, TINY.pairs, train=False, seed=3).pair(i) for i in range(3)]
    return save_pairs(
        tmp_path_factory.mktemp('pairs') / 'pairs.npz',
        src=np.stack([p.src[:, :3] for p in pairs]),
        tgt=np.stack([p.tgt[:, :3] for p in pairs]),
        T_gt=np.stack([p.T_gt for p in pairs]),
        src_normals=np.stack([p.src[:, 3:] for p in pairs]),
        tgt_normals=np.stack([p.tgt[:, 3:] for p in pairs]),
    )


def hand_errors(T_pred: np.ndarray, T_gt: np.ndarray) -> dict[str, float]:
    """Error(R), Error(t), MAE(R), MAE(t) of the paper, written out for one pair."""
    R_p, t_p, R_g, t_g = T_pred[:3, :3], T_pred[:3, 3], T_gt[:3, :3], T_gt[:3, 3]
    cos = np.clip((np.trace(R_g.T @ R_p) - 1) / 2, -1, 1)
    euler = Rotation.from_matrix(R_p).as_euler('xyz', degrees=True) - Rotation.from_matrix(
        R_g
    ).as_euler('xyz', degrees=True)
    euler = (euler + 180) % 360 - 180
    return {
        'error_r': float(np.degrees(np.arccos(cos))),
        'error_t': float(np.linalg.norm(R_g.T @ (t_p - t_g))),
        'mae_r': float(np.abs(euler).mean()),
        'mae_t': float(np.abs(t_p - t_g).mean()),
    }


def test_summary_matches_a_hand_computed_example() -> None:
    # Pair 0: 10 deg about z and 0.1 along x off an identity ground truth; pair 1: exact.
    T_off = np.eye(4)
    T_off[:3, :3] = Rotation.from_euler('z', 10, degrees=True).as_matrix()
    T_off[:3, 3] = [0.1, 0.0, 0.0]
    T_gt = np.eye(4)
    T_gt[:3, :3] = Rotation.from_euler('xyz', [20, 5, 30], degrees=True).as_matrix()
    T_gt[:3, 3] = [0.2, -0.1, 0.3]
    predictions = Predictions(
        T_pred=np.stack([T_off, T_gt]),
        time_s=np.array([0.01, 0.03]),
        T_gt=np.stack([np.eye(4), T_gt]),
    )
    summary = summarise_predictions(predictions)
    assert summary['count'] == 2
    assert summary['error_r_mean'] == pytest.approx(5.0, abs=1e-5)
    assert summary['error_r_median'] == pytest.approx(5.0, abs=1e-5)
    assert summary['error_t_mean'] == pytest.approx(0.05, abs=1e-7)
    assert summary['mae_r_mean'] == pytest.approx(10 / 3 / 2, abs=1e-5)
    assert summary['mae_t_mean'] == pytest.approx(0.1 / 3 / 2, abs=1e-7)
    assert (summary['recall_1deg'], summary['recall_5deg']) == (0.5, 0.5)
    assert summary['time_s_mean'] == pytest.approx(0.02)
    table = format_table(summary, 'two pairs')
    assert 'Error(R)' in table and 'MAE(t)' in table and '5.0000' in table
    assert '50.0 % under 5 deg' in table and 'mean 20.00 ms' in table


def test_eval_on_pairs_file_writes_predictions_and_metrics(
    tmp_path: Path, checkpoint: Path, pairs_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output, summary_path = tmp_path / 'out' / 'pred.npz', tmp_path / 'summary.json'
    status = main(
        [
            '--checkpoint',
            str(checkpoint),
            '--pairs',
            str(pairs_file),
            '--device',
            'cpu',
            '--output',
            str(output),
            '--json',
            str(summary_path),
        ]
    )
    assert status == 0
    printed = capsys.readouterr().out
    assert 'Error(R)' in printed and 'recall' in printed and 'latency per pair' in printed

    with np.load(output) as predicted:
        assert sorted(predicted.files) == ['T_pred', 'time_s']
        T_pred, time_s = predicted['T_pred'], predicted['time_s']
    assert T_pred.shape == (3, 4, 4) and time_s.shape == (3,)
    assert np.all(time_s > 0)
    np.testing.assert_allclose(T_pred[:, 3], np.tile([0, 0, 0, 1], (3, 1)), atol=1e-6)

    # T_pred is the network's answer for each pair, in input order.
    with np.load(pairs_file) as pairs:
        src = np.concatenate([pairs['src'], pairs['src_normals']], -1)
        tgt = np.concatenate([pairs['tgt'], pairs['tgt_normals']], -1)
        T_gt = pairs['T_gt'].astype(np.float64)
    model = ROPNet(TINY_MODEL)
    model.load_state_dict(torch.load(checkpoint, weights_only=True)['state_dict'])
    with torch.no_grad():
        direct = model.eval()(torch.from_numpy(src[2:3]), torch.from_numpy(tgt[2:3]))
    np.testing.assert_allclose(T_pred[2], direct.T_target_source[0].numpy(), atol=1e-5)

    summary = json.loads(summary_path.read_text())
    by_hand = [hand_errors(T_pred[i], T_gt[i]) for i in range(3)]
    assert summary['count'] == 3
    for key in ('error_r', 'error_t', 'mae_r', 'mae_t'):
        assert summary[f'{key}_mean'] == pytest.approx(
            np.mean([e[key] for e in by_hand]), rel=1e-4, abs=1e-6
        ), key
    assert summary['error_r_median'] == pytest.approx(
        np.median([e['error_r'] for e in by_hand]), rel=1e-4
    )
    assert summary['recall_5deg'] == pytest.approx(np.mean([e['error_r'] < 5 for e in by_hand]))
    assert summary['time_s_mean'] == pytest.approx(time_s.mean())


def test_eval_without_ground_truth_or_normals_predicts_only(
    tmp_path: Path, checkpoint: Path, pairs_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with np.load(pairs_file) as pairs:
        bare = save_pairs(tmp_path / 'bare.npz', src=pairs['src'], tgt=pairs['tgt'])
    output = tmp_path / 'pred.npz'
    assert (
        main(
            [
                '--checkpoint',
                str(checkpoint),
                '--pairs',
                str(bare),
                '--output',
                str(output),
                '--batch-size',
                '2',
                '--device',
                'cpu',
                '--json',
                '-',
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert 'no ground truth' in printed and 'estimated normals' in printed
    assert json.loads(printed[printed.index('{') :])['count'] == 3
    with np.load(output) as predicted:
        assert predicted['T_pred'].shape == (3, 4, 4)


def test_eval_on_a_dataset_split(
    tmp_path: Path, checkpoint: Path, dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    summary_path = tmp_path / 'summary.json'
    assert (
        main(
            [
                '--checkpoint',
                str(checkpoint),
                '--data',
                str(dataset),
                '--unseen',
                '--noise',
                '--symmetric',
                'AO',
                '--count',
                '3',
                '--num-points',
                '64',
                '--iters',
                '1',
                '--batch-size',
                '2',
                '--device',
                'cpu',
                '--json',
                str(summary_path),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert 'unseen categories' in printed and 'overlap precision' in printed
    summary = json.loads(summary_path.read_text())
    assert summary['count'] == 3
    assert 0.0 <= summary['overlap_precision_cg'] <= 1.0


def test_summary_by_category_scores_each_category_alone() -> None:
    def turned(axis: str) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler(axis, 10.0, degrees=True).as_matrix()
        return T

    shifted = np.eye(4)
    shifted[:3, 3] = [0.0, 0.3, 0.4]
    predictions = Predictions(
        T_pred=np.stack([turned('z'), np.eye(4), turned('y'), shifted]),
        time_s=np.zeros(4),
        T_gt=np.stack([np.eye(4)] * 4),
    )
    by_category = summarise_by_category(
        predictions, ['cup', 'sofa', 'cup', 'sofa'], symmetric={'cup'}
    )
    assert list(by_category) == ['cup', 'sofa']
    assert by_category['cup']['count'] == 2
    assert by_category['cup']['error_r_mean'] == pytest.approx(10.0, abs=1e-6)
    assert by_category['cup']['error_t_mean'] == pytest.approx(0.0, abs=1e-9)
    # A cup turned about its axis (+y) is not wrong; one turned about z is.
    assert by_category['cup']['error_r_axis_mean'] == pytest.approx(5.0, abs=1e-4)
    assert 'error_r_axis_mean' not in by_category['sofa']
    assert by_category['sofa']['error_r_mean'] == pytest.approx(0.0, abs=1e-4)
    assert by_category['sofa']['error_t_mean'] == pytest.approx(0.25)
    with pytest.raises(InputError, match='3 categories for 4 predictions'):
        summarise_by_category(predictions, ['cup', 'sofa', 'cup'])
    with pytest.raises(InputError, match='ground-truth'):
        summarise_by_category(
            Predictions(T_pred=predictions.T_pred, time_s=np.zeros(4)), ['cup'] * 4
        )


def test_eval_by_category_on_a_split_adds_up_to_the_whole(
    tmp_path: Path,
    checkpoint: Path,
    dataset: Path,
    pairs_file: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    summary_path = tmp_path / 'summary.json'
    assert (
        main(
            [
                '--checkpoint',
                str(checkpoint),
                '--data',
                str(dataset),
                '--count',
                '4',
                '--num-points',
                '64',
                '--iters',
                '1',
                '--batch-size',
                '3',
                '--device',
                'cpu',
                '--by-category',
                '--json',
                str(summary_path),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    summary = json.loads(summary_path.read_text())
    by_category = summary['by_category']
    names = load_split(dataset, 'test').names
    assert set(by_category) == {names[2], names[3]}
    assert all(name in printed for name in by_category)
    assert sum(row['count'] for row in by_category.values()) == summary['count'] == 4
    weighted = sum(row['count'] * row['error_r_mean'] for row in by_category.values()) / 4
    assert weighted == pytest.approx(summary['error_r_mean'])

    with pytest.raises(SystemExit) as usage:
        main(['--checkpoint', str(checkpoint), '--pairs', str(pairs_file), '--by-category'])
    assert usage.value.code == 2
    assert '--by-category needs a dataset split' in capsys.readouterr().err


def test_missing_and_malformed_inputs_fail_clearly(
    tmp_path: Path, checkpoint: Path, pairs_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(['--checkpoint', str(checkpoint), '--pairs', str(tmp_path / 'none.npz')]) == 2
    assert 'pairs file does not exist' in capsys.readouterr().err

    broken = tmp_path / 'broken.npz'
    broken.write_bytes(b'not a zip archive')
    assert main(['--checkpoint', str(checkpoint), '--pairs', str(broken)]) == 2
    assert 'not a readable NPZ file' in capsys.readouterr().err

    wrong = tmp_path / 'wrong.npz'
    np.savez(wrong, src=np.zeros((2, 10, 3), np.float32), tgt=np.zeros((3, 10, 3), np.float32))
    assert main(['--checkpoint', str(checkpoint), '--pairs', str(wrong)]) == 2
    assert 'tgt must be (2, M, 3)' in capsys.readouterr().err

    assert main(['--checkpoint', str(tmp_path / 'none.pt'), '--pairs', str(pairs_file)]) == 2
    assert 'none.pt does not exist' in capsys.readouterr().err

    not_a_checkpoint = tmp_path / 'text.pt'
    not_a_checkpoint.write_text('hello')
    assert main(['--checkpoint', str(not_a_checkpoint), '--pairs', str(pairs_file)]) == 2
    assert 'cannot be read' in capsys.readouterr().err

    with pytest.raises(SystemExit) as usage:
        main(['--pairs', str(pairs_file), '--data', str(tmp_path)])
    assert usage.value.code == 2


def test_summary_reports_the_overlap_auc_of_the_scores() -> None:
    rng = np.random.default_rng(0)
    truth = rng.random((3, 40)) < 0.5
    scores = (rng.random((3, 40)) * 0.8 + 0.2 * truth).astype(np.float32)
    predictions = Predictions(
        T_pred=np.tile(np.eye(4), (3, 1, 1)),
        time_s=np.zeros(3),
        T_gt=np.tile(np.eye(4), (3, 1, 1)),
        overlap_gt=truth,
        overlap_cg=truth,
        overlap_tfmr=truth,
        overlap_score=scores,
    )
    summary = summarise_predictions(predictions)
    positive, negative = scores[truth], scores[~truth]
    brute = ((positive[:, None] > negative) + 0.5 * (positive[:, None] == negative)).mean()
    assert summary['overlap_auc'] == pytest.approx(brute)
    assert 0.5 < summary['overlap_auc_pair_mean'] <= 1.0
    assert 'overlap score ROC AUC' in format_table(summary)
    # Joining parts of different widths pads the scores with NaN, which the AUC leaves out.
    joined = Predictions.concatenate(
        [
            dataclasses.replace(
                predictions,
                **{
                    k: getattr(predictions, k)[:, :30]
                    for k in ('overlap_gt', 'overlap_cg', 'overlap_tfmr', 'overlap_score')
                },
            ),
            predictions,
        ]
    )
    assert np.isnan(joined.overlap_score[:3, 30:]).all()
    assert not joined.overlap_gt[:3, 30:].any()
    expected = overlap_roc_auc([*scores[:, :30], *scores], [*truth[:, :30], *truth]).pooled
    assert summarise_predictions(joined)['overlap_auc'] == pytest.approx(expected)


def test_an_identity_predictor_scores_the_same_rotation_error_in_both_protocols(
    dataset: Path, pairs_file: Path
) -> None:
    def identity_error_r(T_gt: np.ndarray) -> np.ndarray:
        identity = Predictions(
            T_pred=np.tile(np.eye(4), (len(T_gt), 1, 1)), time_s=np.zeros(len(T_gt)), T_gt=T_gt
        )
        return summarise_predictions(identity)['error_r_mean']

    paper = split_dataset(dataset, unseen=False, num_points=64)
    framed = split_dataset(dataset, unseen=False, num_points=64, random_frame=True)
    T_paper = np.stack([paper.pair(i).T_gt for i in range(4)]).astype(np.float64)
    T_framed = np.stack([framed.pair(i).T_gt for i in range(4)]).astype(np.float64)
    assert not np.allclose(T_paper, T_framed)
    assert identity_error_r(T_framed) == pytest.approx(identity_error_r(T_paper), abs=1e-3)

    pairs = load_pairs(pairs_file)
    moved = pairs_in_random_frames(pairs, seed=4)
    assert identity_error_r(moved.T_gt.astype(np.float64)) == pytest.approx(
        identity_error_r(pairs.T_gt.astype(np.float64)), abs=1e-3
    )


def test_eval_both_protocols_on_a_pairs_file(
    tmp_path: Path, checkpoint: Path, pairs_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Extra keys of another tool's file are ignored; labels are computed from T_gt.
    with np.load(pairs_file) as pairs:
        arrays = dict(pairs)
    extra = tmp_path / 'extra.npz'
    np.savez(extra, **arrays, names=np.array(['a', 'b', 'c']))
    output, summary_path = tmp_path / 'pred.npz', tmp_path / 'summary.json'
    common = ['--checkpoint', str(checkpoint), '--pairs', str(extra), '--device', 'cpu']
    status = main(
        [
            *common,
            '--both-protocols',
            '--seed',
            '3',
            '--output',
            str(output),
            '--json',
            str(summary_path),
            '--figure',
            str(tmp_path / 'figures'),
            '--figure-count',
            '2',
        ]
    )
    assert status == 0
    printed = capsys.readouterr().out
    assert 'overlap labels computed' in printed and 'random frames (seed 3)' in printed
    assert 'random frame' in printed and 'ratio' in printed and 'overlap score ROC AUC' in printed
    summary = json.loads(summary_path.read_text())
    framed = summary['random_frame']
    assert summary['count'] == framed['count'] == 3
    for key in ('overlap_auc', 'overlap_auc_pair_mean'):
        assert 0.0 <= summary[key] <= 1.0 and 0.0 <= framed[key] <= 1.0
    with np.load(output) as paper_pred, np.load(tmp_path / 'pred_random_frame.npz') as frame_pred:
        assert not np.allclose(paper_pred['T_pred'], frame_pred['T_pred'])
    figures = sorted((tmp_path / 'figures').iterdir())
    assert [f.name for f in figures] == ['pair_000.png', 'pair_001.png']
    assert figures[0].read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'

    # --random-frame alone: the random-frame half of --both-protocols, frames from --seed.
    assert main([*common, '--random-frame', '--seed', '3', '--json', '-']) == 0
    printed = capsys.readouterr().out
    alone = json.loads(printed[printed.index('{') :])
    assert alone['error_r_mean'] == pytest.approx(framed['error_r_mean'])
    assert 'random_frame' not in alone

    with pytest.raises(SystemExit):
        main([*common, '--partiality', 'view'])
    assert '--partiality makes pairs from a split' in capsys.readouterr().err


def test_eval_random_frames_and_views_on_a_split(
    tmp_path: Path, checkpoint: Path, dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = [
        '--checkpoint',
        str(checkpoint),
        '--data',
        str(dataset),
        '--count',
        '2',
        '--num-points',
        '64',
        '--iters',
        '1',
        '--device',
        'cpu',
        '--json',
        '-',
    ]
    assert main([*common, '--random-frame']) == 0
    printed = capsys.readouterr().out
    assert 'crop, random frames' in printed
    assert json.loads(printed[printed.index('{') :])['count'] == 2
    assert main([*common, '--partiality', 'view']) == 0
    printed = capsys.readouterr().out
    assert 'view)' in printed and 'overlap score ROC AUC' in printed
    assert 0.0 <= json.loads(printed[printed.index('{') :])['overlap_auc'] <= 1.0


class _Terminal(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize('terminal', [False, True])
@pytest.mark.parametrize('no_progress', [False, True])
def test_progress_bar_only_on_a_terminal(
    checkpoint: Path,
    pairs_file: Path,
    capsys: pytest.CaptureFixture[str],
    terminal: bool,
    no_progress: bool,
) -> None:
    stderr = _Terminal() if terminal else io.StringIO()
    argv = ['--checkpoint', str(checkpoint), '--pairs', str(pairs_file), '--device', 'cpu']
    with contextlib.redirect_stderr(stderr):
        assert main(argv + (['--no-progress'] if no_progress else [])) == 0
    assert 'latency per pair' in capsys.readouterr().out  # the table is unchanged
    shown = 'paper protocol' in stderr.getvalue() and '3/3' in stderr.getvalue()
    assert shown == (terminal and not no_progress), stderr.getvalue()
    if not shown:
        assert stderr.getvalue() == ''
