"""A tiny experiment for the training and evaluation tests: a ROPNet small enough to train a few
steps in seconds on a CPU, a six-shape dataset written into a test's folder, and the run options
and logs of ``ropnet-train``. Imported as a plain module, like ``icp_double``; the ``dataset``
fixture is in ``conftest``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import yaml

from ropnet_core.config import (
    CGConfig,
    ModelConfig,
    PairConfig,
    TFMRConfig,
    TrainConfig,
    config_to_dict,
)
from ropnet_core.data.modelnet import write_split
from ropnet_core.data.procedural import family_names, generate_shape
from ropnet_core.training import ExperimentConfig, RunOptions

TINY_MODEL = ModelConfig(
    cg=CGConfig(
        encoder_channels=(8, 16),
        transform_decoder_channels=(16, 7),
        overlap_decoder_channels=(16, 2),
    ),
    tfmr=TFMRConfig(
        num_neighbors=8,
        local_channels=(8, 16),
        attention_channels=16,
        num_attention_blocks=1,
        group_norm_groups=4,
        top_n1=32,
    ),
)
TINY = ExperimentConfig(
    model=TINY_MODEL, pairs=PairConfig(num_points=64), train=TrainConfig(batch_size=2, epochs=3)
)
"""Two categories for training, two held out; 6 training shapes make 3 steps per epoch."""


def write_tiny_dataset(root: Path) -> Path:
    """Six training shapes (categories 0, 1), test shapes of 2, 3 (held out) and 0, 1."""
    names = family_names()[:4]

    def shapes(labels: list[int], seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        made = [
            generate_shape(names[label], np.random.default_rng([seed, i]))
            for i, label in enumerate(labels)
        ]
        return (
            np.stack([p[:128] for p, _ in made]),
            np.stack([n[:128] for _, n in made]),
            np.array(labels),
        )

    write_split(root, 'train', *shapes([0, 1, 0, 1, 0, 1], 0), names)
    write_split(root, 'test', *shapes([2, 3, 2, 3, 0, 1], 1), names)
    return root


def tiny_yaml(path: Path, config: ExperimentConfig = TINY) -> Path:
    """``config`` as a YAML file for ``--config``."""
    path.write_text(yaml.safe_dump(config_to_dict(config)))
    return path


def options(run_dir: Path, data: Path, **kwargs: object) -> RunOptions:
    """Quick-run options on ``data``: two validation pairs, no periodic checkpoints, progress
    bar or TensorBoard; ``kwargs`` override any of them."""
    defaults = {
        'data_dir': data,
        'val_pairs': 2,
        'checkpoint_every': 0,
        'progress': False,
        'tensorboard': False,
    }
    defaults.update(kwargs)
    return RunOptions(run_dir=run_dir, **defaults)  # type: ignore[arg-type]


def read_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV log, by column name."""
    with path.open(newline='') as handle:
        return list(csv.DictReader(handle))
