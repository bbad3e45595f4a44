"""A clean stop on Ctrl-C or SIGTERM: the first signal asks the loop to stop after the step in
progress, checkpoint written; a second one aborts at once."""

from __future__ import annotations

import logging
import signal
import threading
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = ['SignalStop']

LOG = logging.getLogger(__name__)


class SignalStop:
    """Turns the first SIGINT or SIGTERM into a stop request for :func:`train`.

    ``event`` is set by the first signal (training then stops after the step in progress,
    checkpoint written); a second one raises :class:`KeyboardInterrupt` at once. Handlers are
    installed only in the main thread, a signal the process was started ignoring stays ignored
    (SIGINT of a job a non-interactive shell put in the background), and the previous handlers
    come back on exit.

    Attributes:
        event: the stop request to pass to :func:`train`.
        signum: the first signal received, or ``None``.
    """

    def __init__(
        self, signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
    ) -> None:
        self.signals = signals
        self.event = threading.Event()
        self.signum: int | None = None
        self._previous: dict[signal.Signals, Any] = {}

    def _handle(self, signum: int, frame: object) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt
        self.signum = signum
        self.event.set()
        LOG.warning(
            '%s: stopping after the step in progress and writing last.pt (--resume '
            'continues); send it again to abort at once',
            signal.Signals(signum).name,
        )

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
