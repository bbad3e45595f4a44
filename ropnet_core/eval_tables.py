"""``ropnet-eval``'s summaries and tables: the paper's columns, per category, both protocols."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Mapping
from typing import Any

import numpy as np
import torch

from ropnet_core.errors import InputError
from ropnet_core.inference import Predictions
from ropnet_core.metrics import registration_errors, rotation_error_about_axis, summarise

__all__ = [
    'finite_or_none',
    'format_category_table',
    'format_protocol_table',
    'format_table',
    'summarise_by_category',
]


def summarise_by_category(
    predictions: Predictions, categories: list[str], symmetric: Collection[str] = ()
) -> dict[str, dict[str, float]]:
    """The registration metrics of :func:`ropnet_core.metrics.summarise` per category.

    Args:
        predictions: with ground truth, P pairs.
        categories: P category names, the pairs' categories in input order.
        symmetric: the names of categories symmetric about the target frame's +y axis (surfaces
            of revolution); theirs also get ``error_r_axis_mean`` and ``error_r_axis_median``,
            Error(R) after the best turn about that axis
            (:func:`ropnet_core.metrics.rotation_error_about_axis`).

    Returns:
        One summary per category, in order of first appearance.

    Raises:
        InputError: no ground truth, or not one category per prediction.
    """
    if predictions.T_gt is None:
        raise InputError('per-category metrics need ground-truth transforms (T_gt)')
    if len(categories) != len(predictions):
        raise InputError(f'{len(categories)} categories for {len(predictions)} predictions')
    T_pred, T_gt = torch.from_numpy(predictions.T_pred), torch.from_numpy(predictions.T_gt)
    errors = registration_errors(T_pred, T_gt)
    names = np.asarray(categories)
    result = {}
    for name in dict.fromkeys(categories):
        mask = torch.from_numpy(names == name)
        result[name] = summarise(
            dataclasses.replace(
                errors,
                **{
                    field.name: getattr(errors, field.name)[mask]
                    for field in dataclasses.fields(errors)
                },
            )
        )
        if name in symmetric:
            about_axis = rotation_error_about_axis(T_pred[mask], T_gt[mask])
            result[name]['error_r_axis_mean'] = float(about_axis.mean())
            result[name]['error_r_axis_median'] = float(about_axis.median())
    return result


def format_category_table(by_category: Mapping[str, Mapping[str, float]]) -> str:
    """One row per category: pairs, Error(R) mean and median, Error(t) mean, recall at 5 deg
    and, for symmetric categories, the mean Error(R) after the best turn about the axis."""
    header = (
        f'{"category":16}{"pairs":>6}{"Error(R)":>10}{"median":>9}{"Error(t)":>10}'
        f'{"< 5 deg":>9}{"about axis":>12}'
    )
    lines = [header]
    for name, row in by_category.items():
        axis = f'{row["error_r_axis_mean"]:12.3f}' if 'error_r_axis_mean' in row else f'{"-":>12}'
        lines.append(
            f'{name:16}{int(row["count"]):6d}{row["error_r_mean"]:10.3f}'
            f'{row["error_r_median"]:9.3f}{row["error_t_mean"]:10.4f}'
            f'{100 * row["recall_5deg"]:8.1f}%{axis}'
        )
    if any('error_r_axis_mean' in row for row in by_category.values()):
        lines.append(
            '(about axis: mean Error(R) after the best turn about +y, for the symmetric '
            'categories, whose turn about it the clouds do not show)'
        )
    return '\n'.join(lines)


def finite_or_none(value: Any) -> Any:
    """JSON has no NaN or infinity: such floats become null, also inside nested mappings."""
    if isinstance(value, Mapping):
        return {key: finite_or_none(item) for key, item in value.items()}
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _cell(summary: Mapping[str, float], key: str, digits: int) -> str:
    value = summary.get(key)
    return f'{value:>10.{digits}f}' if value is not None else f'{"-":>10}'


def format_table(summary: Mapping[str, float], description: str = '') -> str:
    """The paper's columns (means and medians), recalls, overlap precision and latency.

    Args:
        summary: the output of :func:`ropnet_core.inference.summarise_predictions`.
        description: a header line (which pairs, which checkpoint).
    """
    lines = [description] if description else []
    if 'error_r_mean' in summary:
        lines += [
            f'{"":8}{"Error(R)":>10}{"Error(t)":>10}{"MAE(R)":>10}{"MAE(t)":>10}',
            f'{"mean":8}'
            + ''.join(
                _cell(summary, k, d)
                for k, d in (
                    ('error_r_mean', 4),
                    ('error_t_mean', 5),
                    ('mae_r_mean', 4),
                    ('mae_t_mean', 5),
                )
            ),
            f'{"median":8}'
            + ''.join(
                _cell(summary, k, d)
                for k, d in (
                    ('error_r_median', 4),
                    ('error_t_median', 5),
                    ('mae_r_median', 4),
                    ('mae_t_median', 5),
                )
            ),
            (
                f'recall: {100 * summary["recall_1deg"]:.1f} % under 1 deg, '
                f'{100 * summary["recall_5deg"]:.1f} % under 5 deg (Error(R) in deg)'
            ),
        ]
    else:
        lines.append('no ground truth (T_gt) for these pairs: predictions only')
    if 'overlap_precision_cg' in summary:
        lines.append(
            f'overlap precision / recall (d = 0.05): CG {summary["overlap_precision_cg"]:.3f} / '
            f'{summary["overlap_recall_cg"]:.3f}, TFMR {summary["overlap_precision_tfmr"]:.3f}'
            f' / {summary["overlap_recall_tfmr"]:.3f}'
        )
    if 'overlap_auc' in summary:
        lines.append(
            f'overlap score ROC AUC: {summary["overlap_auc"]:.3f} pooled, '
            f'{summary["overlap_auc_pair_mean"]:.3f} mean over pairs (0.5 = chance)'
        )
    lines.append(
        f'latency per pair: mean {1e3 * summary["time_s_mean"]:.2f} ms, median '
        f'{1e3 * summary["time_s_median"]:.2f} ms ({int(summary["count"])} pairs)'
    )
    return '\n'.join(lines)


_PROTOCOL_ROWS = (
    ('Error(R) mean', 'error_r_mean', 4),
    ('Error(R) median', 'error_r_median', 4),
    ('Error(t) mean', 'error_t_mean', 5),
    ('Error(t) median', 'error_t_median', 5),
    ('MAE(R) mean', 'mae_r_mean', 4),
    ('MAE(t) mean', 'mae_t_mean', 5),
    ('recall < 1 deg', 'recall_1deg', 3),
    ('recall < 5 deg', 'recall_5deg', 3),
    ('overlap AUC', 'overlap_auc', 3),
    ('overlap AUC/pair', 'overlap_auc_pair_mean', 3),
    ('precision CG', 'overlap_precision_cg', 3),
    ('latency (ms)', 'time_s_mean', 2),
)


def format_protocol_table(paper: Mapping[str, Any], random_frame: Mapping[str, Any]) -> str:
    """The paper protocol's and the random-frame protocol's metrics side by side, with the
    ratio random-frame / paper (1 = no change; above 1 for an error: worse in random frames).

    Args:
        paper: :func:`ropnet_core.inference.summarise_predictions` of the paper protocol.
        random_frame: that of the random-frame protocol (the same pairs in random frames).
    """
    lines = [f'{"":18}{"paper":>12}{"random frame":>14}{"ratio":>9}']
    for label, key, digits in _PROTOCOL_ROWS:
        if key not in paper or key not in random_frame:
            continue
        scale = 1e3 if key == 'time_s_mean' else 1.0
        a, b = scale * float(paper[key]), scale * float(random_frame[key])
        ratio = f'{b / a:9.2f}' if a != 0.0 and math.isfinite(a) and math.isfinite(b) else '-'
        lines.append(f'{label:18}{a:12.{digits}f}{b:14.{digits}f}{ratio:>9}')
    return '\n'.join(lines)
