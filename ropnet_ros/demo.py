"""``ropnet-demo``: ROPNet end to end on built-in data with the packaged checkpoint.

Sequence mode (the default) simulates a short scan sequence (:mod:`ropnet_ros.simulate`, a
depth camera orbiting objects on a turntable by default), replays it through ``register_node``'s
frame-to-frame tracking with the ROPNet ``Registrar`` (:func:`ropnet_ros.replay.replay`) and
prints one row per frame (status, fitness, relative pose error against the ground truth,
latency), then the trajectory errors and the files written. Everything goes into a fresh
folder::

    ropnet_demo/            (ropnet_demo_2, _3, ... when it exists: nothing is overwritten)
      simulation/           bag/ (/points, /ground_truth), ground_truth.tum, simulation.json
      replay/               bag/ (the node's outputs), trajectory.tum, trajectory.png,
                            errors.png, errors.csv, summary.json, parameters.yaml

Pair mode (``--pair``) registers one sample pair of the procedural shape generator, made with
the paper's test-time protocol (:func:`ropnet_core.data.pairs.make_pair`), with the network alone
(no preprocessing, no ICP) and prints the recovered transform, the ground truth and the paper's
errors. It writes nothing.

Both use ``ropnet_core/weights/ropnet_default.pt`` unless ``--checkpoint`` names another; a
missing checkpoint is reported before anything is written (exit code 1). The modes live in
:mod:`ropnet_ros.demo_sequence` and :mod:`ropnet_ros.demo_pair`; this module is the CLI and
re-exports them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ropnet_core.checkpoint import default_checkpoint_path, validate_checkpoint_path
from ropnet_core.errors import CheckpointError, RopnetError
from ropnet_ros.demo_pair import DEFAULT_FAMILY, PairDemo, format_pair, pair_demo
from ropnet_ros.demo_sequence import (
    DEFAULT_FRAMES,
    TABLE_HEADER,
    FrameRow,
    SequenceDemo,
    format_sequence_summary,
    fresh_output_dir,
    sequence_demo,
)
from ropnet_ros.scenes import SCENARIOS

__all__ = [
    'DEFAULT_FAMILY',
    'DEFAULT_FRAMES',
    'DEFAULT_OUTPUT',
    'TABLE_HEADER',
    'FrameRow',
    'PairDemo',
    'SequenceDemo',
    'format_pair',
    'format_sequence_summary',
    'fresh_output_dir',
    'main',
    'pair_demo',
    'resolve_checkpoint',
    'sequence_demo',
]

DEFAULT_OUTPUT = Path('ropnet_demo')


def resolve_checkpoint(path: str | Path | None) -> Path:
    """The checkpoint to use: ``path``, or the packaged default when None.

    Raises:
        CheckpointError: the file does not exist; for the default, the message says that no
            trained checkpoint is packaged yet and how to pass one.
    """
    if path is not None:
        return validate_checkpoint_path(path)
    default = default_checkpoint_path()
    if not default.is_file():
        raise CheckpointError(
            f'no trained checkpoint is packaged yet: {default} does not exist. Train one '
            '(ropnet-train, see the README) and export it there, or pass --checkpoint PATH '
            "(e.g. a training run's best.pt)"
        )
    return default


def _frames(text: str) -> int:
    value = int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f'needs at least 2 frames, got {value}')
    return value


def _add_mode_arguments(parser: argparse.ArgumentParser) -> None:
    """The mode (sequence or ``--pair``), its figure and the checkpoint."""
    parser.add_argument(
        '--pair',
        action='store_true',
        help='register one procedural sample pair with the network alone and '
        'print the transform and its errors (writes nothing unless --figure)',
    )
    parser.add_argument(
        '--random-frame',
        action='store_true',
        help='with --pair: put the pair in a random world frame',
    )
    parser.add_argument(
        '--figure',
        type=Path,
        default=None,
        help='with --pair: write a PNG of the aligned pair coloured by overlap score',
    )
    parser.add_argument(
        '--checkpoint',
        type=Path,
        default=None,
        help=f'ROPNet checkpoint (default: the packaged '
        f'ropnet_core/weights/{default_checkpoint_path().name})',
    )


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The output folder, the sequence or pair to make and the device."""
    from ropnet_core.data.procedural import family_names

    parser.add_argument(
        '--output',
        type=Path,
        default=DEFAULT_OUTPUT,
        help='output folder; when it exists, the first free OUTPUT_2, '
        'OUTPUT_3, ... is used (default: ./ropnet_demo)',
    )
    parser.add_argument(
        '--frames',
        type=_frames,
        default=DEFAULT_FRAMES,
        help=f'frames of the sequence (default {DEFAULT_FRAMES})',
    )
    parser.add_argument(
        '--scene',
        choices=SCENARIOS,
        default='turntable',
        help='turntable (depth camera, objects) or street (LiDAR); default turntable',
    )
    parser.add_argument(
        '--seed',
        type=int,
        default=0,
        help='seed of the scene and noise (or of the shape and pair)',
    )
    parser.add_argument(
        '--family',
        choices=family_names(),
        default=DEFAULT_FAMILY,
        help=f'shape family of the --pair sample (default {DEFAULT_FAMILY})',
    )
    parser.add_argument(
        '--device',
        default='cpu',
        help="torch device of the network: 'cpu', 'cuda' or 'cuda:N' (default cpu)",
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='ropnet-demo',
        description="Simulate a short scan sequence, replay it through register_node's "
        'tracking with the packaged ROPNet checkpoint and print per-frame and '
        'summary errors against the ground truth (outputs in a fresh folder); '
        'or, with --pair, register one built-in sample pair with the network.',
    )
    _add_mode_arguments(parser)
    _add_run_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ropnet-demo``.

    Returns:
        0 on success, 1 on an error (message on stderr, e.g. no checkpoint), 130 on Ctrl-C.
    """
    from ropnet_core.device import resolve_device

    args = _parser().parse_args(argv)
    try:
        device = str(resolve_device(args.device))
        checkpoint = resolve_checkpoint(args.checkpoint)
        print(f'checkpoint: {checkpoint}', flush=True)
        if args.pair:
            print(
                format_pair(
                    pair_demo(
                        checkpoint,
                        family=args.family,
                        seed=args.seed,
                        device=device,
                        random_frame=args.random_frame,
                        figure=args.figure,
                    )
                )
            )
            return 0
        demo = sequence_demo(
            args.output,
            checkpoint,
            scene=args.scene,
            num_frames=args.frames,
            seed=args.seed,
            device=device,
        )
    except RopnetError as err:
        print(f'ropnet-demo: error: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    print(format_sequence_summary(demo))
    return 130 if demo.summary.interrupted or demo.simulation.interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
