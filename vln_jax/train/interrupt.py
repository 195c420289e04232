"""Stop a training run cleanly on SIGTERM: finish the step, checkpoint, then stop.

``timeout``, SLURM pre-emption and ``kill`` send SIGTERM. Python's default handling kills the
process at once and loses every step since the last checkpoint. Inside :class:`StopOnSignal`
the signal only sets a flag; the training loop checks it after each step, saves a checkpoint
of that step and raises :class:`TrainingStopped`. Rerunning the same command resumes from that
checkpoint (the loop's resume path), so no step is lost or repeated.

A signal that arrives during an XLA compile is handled when the compile returns (Python runs
signal handlers between bytecodes), so give ``timeout -k`` a grace of a compile or more.
Handlers can only be installed from the main thread; elsewhere the context does nothing (and
``requested`` stays False).
"""

from __future__ import annotations

import signal
import threading
from typing import Any


class TrainingStopped(RuntimeError):
    """Raised by a training loop after a signal: ``iteration`` is the last finished step,
    ``checkpoint`` the folder saved for it (resume from there), ``signum`` the signal."""

    def __init__(self, iteration: int, checkpoint: str | None, signum: int):
        self.iteration, self.checkpoint, self.signum = iteration, checkpoint, signum
        name = signal.Signals(signum).name
        where = f"checkpoint {checkpoint}" if checkpoint else "no checkpoint (not the lead process)"
        super().__init__(f"stopped by {name} after iteration {iteration}; {where}; "
                         "rerun the same command to resume")

    @property
    def exit_code(self) -> int:
        """The shell's convention for death by a signal (143 for SIGTERM)."""
        return 128 + self.signum


class StopOnSignal:
    """Context manager turning ``signals`` (default SIGTERM) into a flag, ``requested``.

    The previous handlers come back on exit. A second signal while the flag is set is
    handled the same way (the loop is already stopping)."""

    def __init__(self, signals: tuple[int, ...] = (signal.SIGTERM,)):
        self.signals = signals
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, frame: Any) -> None:  # noqa: ARG002 (signal API)
        self.signum = signum

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()
