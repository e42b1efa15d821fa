"""Stopping a training loop cleanly: SIGINT/SIGTERM ask it to finish the current iteration,
checkpoint and return, instead of killing it between two checkpoints."""
from __future__ import annotations

import contextlib
import signal
import threading


class StopOnSignals:
    """Mixin of the trainers: `train()` runs `_train()` with SIGINT/SIGTERM calling
    `request_stop` (main thread only); `_train` checks `stop_requested` every iteration."""

    stop_requested: bool = False

    def request_stop(self, *_signal_args) -> None:
        """Finish the current iteration, then checkpoint and return."""
        self.stop_requested = True

    @contextlib.contextmanager
    def _stop_on_signals(self):
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {sig: signal.signal(sig, self.request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)

    def train(self) -> dict:
        """Train until the run's budget or a stop request; always ends on a checkpoint."""
        with self._stop_on_signals():
            return self._train()

    def _train(self) -> dict:
        raise NotImplementedError
