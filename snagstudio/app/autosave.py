"""autosave.py
--------------
Autosave: the current design written atomically whenever it changed, so a crash loses nothing.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from snagstudio.errors import OutputError

from .design import save_design
from .state import DesignState

log = logging.getLogger("snagstudio.app")


class Autosaver:
    """Atomically write the current design to ``path`` whenever it changed, at most every ``interval`` s.

    :meth:`mark` is called on every edit (cheap); a daemon thread (started by :meth:`start`) or an
    explicit :meth:`flush` does the writing, so a paint stroke does not fsync 20 times a second.
    """

    def __init__(self, state: DesignState, path: str | Path, interval: float = 0.5) -> None:
        self.state = state
        self.path = Path(path)
        self.interval = float(interval)
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.writes = 0
        self.last_error: str | None = None

    def mark(self, *_args) -> None:
        self._dirty.set()

    def flush(self) -> bool:
        """Write now if there is anything unsaved; returns True when a file was written."""
        if not self._dirty.is_set():
            return False
        self._dirty.clear()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            save_design(self.path, self.state.design)
        except (OSError, OutputError) as exc:  # a full disk must not kill the app; retry on the next edit
            self.last_error = f"autosave to {self.path} failed: {exc}"
            log.error(self.last_error)
            self._dirty.set()
            return False
        self.writes += 1
        self.last_error = None
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._dirty.wait(timeout=0.25):
                self._stop.wait(self.interval)  # let a stroke finish before writing
                self.flush()

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="snagstudio-autosave", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self.flush()
