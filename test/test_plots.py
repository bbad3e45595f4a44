"""plots.overlap_figure writes a readable PNG and refuses bad arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ropnet_core.errors import InputError
from ropnet_core.plots import overlap_figure

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def clouds() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    tgt = rng.normal(size=(200, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [20, 10, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.2, -0.1, 0.3]
    src = (tgt[:150] - T[:3, 3]) @ T[:3, :3]  # T maps src onto the first 150 target points
    return src, tgt, T


def png_size(data: bytes) -> tuple[int, int]:
    """Width and height from the IHDR chunk."""
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b'IHDR'
    return int.from_bytes(data[16:20], 'big'), int.from_bytes(data[20:24], 'big')


def test_overlap_figure_writes_a_png(tmp_path: Path) -> None:
    src, tgt, T = clouds()
    scores = np.linspace(0.0, 1.0, len(src))
    truth = scores > 0.5
    path = overlap_figure(src, tgt, T, scores, truth, tmp_path / 'pair.png', title='pair 0')
    data = path.read_bytes()
    width, height = png_size(data)
    assert len(data) > 10_000 and width > height > 300  # two panels side by side
    single = overlap_figure(src, tgt, T, scores, None, tmp_path / 'scores.png')
    assert png_size(single.read_bytes())[0] < width
    bare = overlap_figure(src, tgt, T, None, None, tmp_path / 'bare.png')
    assert bare.read_bytes()[:8] == PNG_SIGNATURE
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bare.png', 'pair.png', 'scores.png']


def test_overlap_figure_refuses_bad_arrays(tmp_path: Path) -> None:
    src, tgt, T = clouds()
    scores = np.zeros(len(src))
    with pytest.raises(InputError, match='scores must be'):
        overlap_figure(src, tgt, T, scores[:-1], None, tmp_path / 'x.png')
    with pytest.raises(InputError, match='truth must be'):
        overlap_figure(src, tgt, T, scores, scores, tmp_path / 'x.png')
    with pytest.raises(InputError, match='T must be'):
        overlap_figure(src, tgt, T[:3], scores, None, tmp_path / 'x.png')
    with pytest.raises(InputError, match='src must be'):
        overlap_figure(src[:, :2], tgt, T, None, None, tmp_path / 'x.png')
    assert not (tmp_path / 'x.png').exists()
