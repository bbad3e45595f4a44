"""The long fuzzing run: the CI fuzz tests with ``--scale`` times their examples, random seed.

CI runs the property tests of ``test/test_fuzz_pointcloud2.py``, ``test/test_fuzz_node.py``
and the checkpoint fuzzing of ``test/test_hardening_checkpoints.py`` with their CI example
counts (derandomised); this script runs the same tests once with ``ROPNET_FUZZ_SCALE=--scale``
and a random (printed, reproducible) hypothesis seed, in a subprocess, and reports the examples
each test passed (from hypothesis' statistics), their total and the outcome.

    nice -n 19 env OMP_NUM_THREADS=1 python benchmarks/fuzz_long.py [--scale 5] [--seed N]
        [--output fuzz_long.json]

Exit code: pytest's (0 when every property held).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROPERTIES = (
    'test/test_fuzz_pointcloud2.py::test_converter_raises_only_its_error_and_decodes_exactly',
    'test/test_fuzz_pointcloud2.py::test_nasty_but_well_formed_clouds_give_only_finite_points',
    'test/test_fuzz_pointcloud2.py::test_rclpy_and_rosbags_messages_behave_like_the_reference',
    'test/test_fuzz_node.py::test_bad_messages_never_crash_and_valid_frames_still_register',
    (
        'test/test_fuzz_node.py::'
        'test_a_misbehaving_registrar_never_crashes_the_node_or_moves_the_pose'
    ),
    'test/test_hardening_checkpoints.py::test_every_truncation_is_a_clear_error',
    'test/test_hardening_checkpoints.py::test_corrupted_bytes_never_escape_as_another_error',
)
"""The hypothesis properties (the deterministic tests do not scale)."""
_TEST = re.compile(r'^(test/\S+::\S+):\s*$')
_PASSING = re.compile(r'-\s*(\d+) passing')


def passing_examples(output: str) -> dict[str, int]:
    """Test id -> passing examples of its generate phase, from ``--hypothesis-show-statistics``."""
    counts: dict[str, int] = {}
    current = None
    for line in output.splitlines():
        header = _TEST.match(line.strip())
        if header:
            current = header.group(1)
            continue
        found = _PASSING.search(line)
        if current is not None and found and 'generate phase' not in line:
            counts[current] = counts.get(current, 0) + int(found.group(1))
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        '--scale', type=float, default=5.0, help='multiplies every CI example count (default 5)'
    )
    parser.add_argument('--seed', type=int, help='hypothesis seed (default: random)')
    parser.add_argument('--output', type=Path, help='write the figures as JSON')
    args = parser.parse_args(argv)
    seed = args.seed if args.seed is not None else random.randrange(2**32)
    command = [
        sys.executable,
        '-m',
        'pytest',
        *PROPERTIES,
        '-q',
        '-p',
        'no:cacheprovider',
        '--hypothesis-show-statistics',
        f'--hypothesis-seed={seed}',
    ]
    env = dict(os.environ, ROPNET_FUZZ_SCALE=str(args.scale))
    print(f'ROPNET_FUZZ_SCALE={args.scale} {" ".join(command[1:])}', flush=True)
    start = time.perf_counter()
    process = subprocess.run(
        command, cwd=ROOT, env=env, capture_output=True, text=True, check=False
    )
    wall_s = time.perf_counter() - start
    output = process.stdout + process.stderr
    counts = passing_examples(output)
    summary = [line for line in output.splitlines() if re.search(r'\d+ (passed|failed)', line)]
    report = {
        'scale': args.scale,
        'seed': seed,
        'exit_code': process.returncode,
        'wall_s': wall_s,
        'passing_examples': counts,
        'total': sum(counts.values()),
        'pytest': summary[-1] if summary else '',
    }
    for test, count in counts.items():
        print(f'{count:8d}  {test}')
    print(f'{report["total"]:8d}  total in {wall_s:.0f} s, seed {seed}: {report["pytest"]}')
    if process.returncode != 0:
        print(output[-20000:])
    if args.output is not None:
        args.output.write_text(json.dumps(report, indent=2) + '\n', encoding='utf-8')
    return process.returncode


if __name__ == '__main__':
    raise SystemExit(main())
