"""Pictures of a registered pair: both clouds aligned, the source coloured by its overlap score.

Matplotlib's Agg renderer only (no display needed); a figure is drawn on its own
:class:`matplotlib.figure.Figure`, so nothing touches pyplot's global state.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ropnet_core.atomic import atomic_open
from ropnet_core.errors import InputError

__all__ = ['overlap_figure']

_TARGET_COLOUR = '0.55'
_TRUTH_COLOURS = ListedColormap(['#3b6fb6', '#e8702a'])  # outside, inside the overlap
_VIEW = {'elev': 25.0, 'azim': -60.0}


def _cloud(name: str, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise InputError(f'{name} must be (N > 0, 3), got {points.shape}')
    if not np.isfinite(points).all():
        raise InputError(f'{name} holds NaN or infinite values')
    return points


def _marker(colour: Any, label: str) -> Line2D:
    return Line2D([], [], marker='o', linestyle='', color=colour, markersize=5, label=label)


def _equal_axes(axes: Any, points: np.ndarray) -> None:
    """Same scale on x, y and z, so the shape is not squashed."""
    centre = (points.max(0) + points.min(0)) / 2.0
    half = float((points.max(0) - points.min(0)).max()) / 2.0 or 1.0
    axes.set_xlim(centre[0] - half, centre[0] + half)
    axes.set_ylim(centre[1] - half, centre[1] + half)
    axes.set_zlim(centre[2] - half, centre[2] + half)
    axes.set_box_aspect((1.0, 1.0, 1.0))


def _checked_figure_inputs(
    src: np.ndarray,
    tgt: np.ndarray,
    T: np.ndarray,
    scores: np.ndarray | None,
    truth: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The arrays of :func:`overlap_figure`, checked: src (N, 3), tgt (M, 3), T (4, 4) float64,
    scores (N,) float64 or None, truth (N,) bool or None.

    Raises:
        InputError: an array of the wrong shape or with non-finite values.
    """
    src = _cloud('src', src)
    tgt = _cloud('tgt', tgt)
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f'T must be a finite (4, 4) transform, got shape {T.shape}')
    if scores is not None:
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if scores.shape != (len(src),):
            raise InputError(f'scores must be ({len(src)},), got {scores.shape}')
    if truth is not None:
        truth = np.asarray(truth).reshape(-1)
        if truth.dtype != np.bool_ or truth.shape != (len(src),):
            raise InputError(f'truth must be ({len(src)},) bool, got {truth.shape} {truth.dtype}')
    return src, tgt, T, scores, truth


def _score_panel(
    figure: Figure,
    panels: int,
    tgt: np.ndarray,
    aligned: np.ndarray,
    scores: np.ndarray | None,
    both: np.ndarray,
) -> None:
    """Left panel: the (N, 3) aligned source by its (N,) scores (or in one colour) over the
    (M, 3) target in grey; ``both`` (N + M, 3) sets the axes."""
    axes = figure.add_subplot(1, panels, 1, projection='3d')
    axes.scatter(*tgt.T, s=2, c=_TARGET_COLOUR, alpha=0.35, depthshade=False, label='target')
    if scores is None:
        axes.scatter(*aligned.T, s=4, c='#e8702a', depthshade=False, label='source')
        axes.set_title('source (aligned) over target')
    else:
        order = np.argsort(scores)  # high scores drawn last, on top
        drawn = axes.scatter(
            *aligned[order].T,
            s=4,
            c=scores[order],
            cmap='viridis',
            vmin=0.0,
            vmax=1.0,
            depthshade=False,
        )
        figure.colorbar(drawn, ax=axes, shrink=0.6, pad=0.08, label='overlap score')
        axes.set_title('source by predicted overlap score')
    axes.legend(handles=[_marker(_TARGET_COLOUR, 'target')], loc='upper left', fontsize='small')
    _equal_axes(axes, both)
    axes.view_init(**_VIEW)


def _truth_panel(
    figure: Figure, tgt: np.ndarray, aligned: np.ndarray, truth: np.ndarray, both: np.ndarray
) -> None:
    """Right panel: the (N, 3) aligned source by its (N,) bool true overlap over the (M, 3)
    target; ``both`` (N + M, 3) sets the axes."""
    axes = figure.add_subplot(1, 2, 2, projection='3d')
    axes.scatter(*tgt.T, s=2, c=_TARGET_COLOUR, alpha=0.35, depthshade=False)
    axes.scatter(
        *aligned.T,
        s=4,
        c=truth.astype(float),
        cmap=_TRUTH_COLOURS,
        vmin=0.0,
        vmax=1.0,
        depthshade=False,
    )
    axes.set_title(f'true overlap: {int(truth.sum())} of {len(truth)} source points')
    axes.legend(
        handles=[
            _marker(_TRUTH_COLOURS(1.0), 'source, in the overlap'),
            _marker(_TRUTH_COLOURS(0.0), 'source, outside'),
            _marker(_TARGET_COLOUR, 'target'),
        ],
        loc='upper left',
        fontsize='small',
    )
    _equal_axes(axes, both)
    axes.view_init(**_VIEW)


def overlap_figure(
    src: np.ndarray,
    tgt: np.ndarray,
    T: np.ndarray,
    scores: np.ndarray | None,
    truth: np.ndarray | None = None,
    path: str | os.PathLike[str] = 'overlap.png',
    title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Write a PNG of the target and of the source moved by ``T`` (3-D scatter plots).

    Left: the source coloured by ``scores`` (colour bar 0-1) over the target in grey. Right,
    where ``truth`` is given: the same source coloured by the true overlap (orange inside,
    blue outside).

    Args:
        src: (N, 3) source points, in the source frame.
        tgt: (M, 3) target points.
        T: (4, 4) ``T_target_source`` aligning them (the prediction, or the ground truth).
        scores: (N,) source overlap scores in [0, 1], or None (the source in one colour).
        truth: (N,) bool true source overlap, or None.
        path: the PNG to write (atomically); its folder must exist.
        title: a line above the panels.
        dpi: resolution.

    Returns:
        ``path``.

    Raises:
        InputError: arrays of the wrong shape or non-finite values.
    """
    src, tgt, T, scores, truth = _checked_figure_inputs(src, tgt, T, scores, truth)
    aligned = src @ T[:3, :3].T + T[:3, 3]
    both = np.concatenate([aligned, tgt])

    panels = 1 if truth is None else 2
    figure = Figure(figsize=(5.6 * panels, 5.0), dpi=dpi, layout='constrained')
    FigureCanvasAgg(figure)
    if title:
        figure.suptitle(title)
    _score_panel(figure, panels, tgt, aligned, scores, both)
    if truth is not None:
        _truth_panel(figure, tgt, aligned, truth, both)

    buffer = io.BytesIO()
    figure.savefig(buffer, format='png')
    path = Path(path)
    with atomic_open(path) as handle:
        handle.write(buffer.getvalue())
    return path
