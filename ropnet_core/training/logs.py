"""The logs of a run: ``train_log.csv`` (one row per step), ``val_log.csv`` (one row per epoch),
the same scalars as TensorBoard event files under ``tensorboard/``, and ``summary.json``
(where and why the run stopped)."""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ropnet_core.atomic import atomic_open

__all__ = ['CsvLog', 'RunLogs', 'TrainSummary', 'write_summary', 'write_text_atomic']

LOG = logging.getLogger(__name__)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a crash never leaves half a file."""
    with atomic_open(path, 'w') as handle:
        handle.write(text)


class CsvLog:
    """Append-only CSV with a fixed header; on resume, rows past the resumed step are dropped
    (they were logged after the checkpoint that the run restarts from)."""

    def __init__(self, path: Path, fields: tuple[str, ...], keep_until_step: int | None) -> None:
        self.path = path
        self.fields = fields
        rows: list[dict[str, str]] = []
        if keep_until_step is not None and path.is_file():
            with path.open(newline='', encoding='utf-8') as handle:
                rows = [
                    row
                    for row in csv.DictReader(handle)
                    if row.get('global_step', '').isdigit()
                    and int(row['global_step']) <= keep_until_step
                ]
        self.handle = path.open('w', newline='', encoding='utf-8')
        self.writer = csv.DictWriter(self.handle, fieldnames=fields, extrasaction='ignore')
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.handle.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self.writer.writerow(
            {k: (f'{v:.6g}' if isinstance(v, float) else v) for k, v in row.items()}
        )

    def flush(self) -> None:
        self.handle.flush()

    def close(self) -> None:
        self.handle.close()


def _open_tensorboard(folder: Path, purge_step: int | None) -> Any:
    """A TensorBoard ``SummaryWriter``, or ``None`` (with a warning) without TensorBoard."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        LOG.warning(
            'TensorBoard logging disabled (%s); pip install tensorboard, or the '
            "package's [train] extra, to enable it",
            err,
        )
        return None
    return SummaryWriter(str(folder), purge_step=purge_step)


class RunLogs:
    """The step log, the epoch log and TensorBoard of one run folder (rank 0 only).

    Args:
        run_dir: the run folder.
        train_fields: columns of ``train_log.csv``.
        val_fields: columns of ``val_log.csv``.
        resumed_at: the global step a resumed run continues from (later rows are dropped and
            TensorBoard purges later events), or ``None`` for a new run.
        tensorboard: also write TensorBoard event files.
    """

    def __init__(
        self,
        run_dir: Path,
        train_fields: tuple[str, ...],
        val_fields: tuple[str, ...],
        resumed_at: int | None,
        tensorboard: bool,
    ) -> None:
        self.train = CsvLog(run_dir / 'train_log.csv', train_fields, resumed_at)
        self.val = CsvLog(run_dir / 'val_log.csv', val_fields, resumed_at)
        self.tb: Any = None
        if tensorboard:
            purge = resumed_at + 1 if resumed_at is not None else None
            self.tb = _open_tensorboard(run_dir / 'tensorboard', purge)

    def scalars(self, prefix: str, values: Mapping[str, float], step: int) -> None:
        """TensorBoard scalars ``prefix + name`` at ``step`` (nothing without TensorBoard)."""
        if self.tb is not None:
            for name, value in values.items():
                self.tb.add_scalar(f'{prefix}{name}', value, step)

    def flush(self) -> None:
        self.train.flush()
        self.val.flush()
        if self.tb is not None:
            self.tb.flush()

    def close(self) -> None:
        self.train.close()
        self.val.close()
        if self.tb is not None:
            self.tb.close()


@dataclass(frozen=True)
class TrainSummary:
    """Where a run stopped.

    Attributes:
        stop_reason: ``epochs`` (all done), ``max_steps``, ``time_budget`` or ``interrupted``
            (the ``stop`` event of the trainer was set, e.g. by Ctrl-C or SIGTERM).
        global_step: optimiser steps taken in total.
        epoch: completed epochs.
        best_error_r: lowest validation mean Error(R) so far (deg; ``inf`` without validation).
        last_val: metrics of the last validation (empty if none ran).
        world_size: number of data-parallel ranks.
        rank_weight_digests: SHA-256 of every rank's final weights (all equal when healthy).
        last_checkpoint: path of ``last.pt``.
        best_checkpoint: path of ``best.pt`` or ``None`` if none was written.
    """

    stop_reason: str
    global_step: int
    epoch: int
    best_error_r: float
    last_val: dict[str, float]
    world_size: int
    rank_weight_digests: list[str]
    last_checkpoint: Path
    best_checkpoint: Path | None


def write_summary(path: Path, summary: TrainSummary, elapsed_s: float) -> None:
    """``summary`` as JSON, with this invocation's wall time ``elapsed_s`` (s)."""
    record = dataclasses.asdict(summary)
    record.update(
        last_checkpoint=str(summary.last_checkpoint),
        best_checkpoint=str(summary.best_checkpoint or ''),
        best_error_r=summary.best_error_r if math.isfinite(summary.best_error_r) else None,
        elapsed_s=elapsed_s,
    )
    write_text_atomic(path, json.dumps(record, indent=2))
