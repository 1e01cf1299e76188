"""Model libraries' logs and downloads, routed through the service's own logging.

Two things the libraries do on their own that a service must not:

* **Their own handlers.** ``huggingface_hub`` adds a stderr handler to its
  logger and lets records propagate as well, so each of its lines (a hub
  download retry) appears twice; ``transformers`` prints through a handler
  of its own in its own format; ``open_clip`` logs every step of building a
  model at INFO. :func:`route_library_logs` removes the libraries' handlers
  so their records reach the service's one handler once, and keeps their
  chatter below WARNING out.
* **Progress without a terminal.** Hub downloads draw a tqdm bar, which
  under ``reflexnav up`` (output through a pipe, no TTY) shows nothing
  useful for a 1.2 GB first download. Inside :func:`download_progress` a
  download reports itself as log lines instead: percent and MB at most every
  ``interval_s`` seconds, and once when it completes.

torch, transformers and huggingface_hub are imported here only when a
function runs, by then the backend that needs them has imported them.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import sys
import time
from typing import Any, Iterator

log = logging.getLogger("reflexnav.download")

#: Libraries whose loggers get their own handlers or talk at INFO while loading a model.
LIBRARY_LOGGERS = ("huggingface_hub", "transformers", "sentence_transformers", "open_clip", "timm")
PROGRESS_INTERVAL_S = 5.0


def route_library_logs(level: int = logging.WARNING) -> None:
    """Send the libraries' records through the root handler only, at ``level`` and above."""
    for name in LIBRARY_LOGGERS:
        logger = logging.getLogger(name)
        for handler in list(logger.handlers):
            logger.removeHandler(handler)
        logger.propagate = True
        logger.setLevel(level)


def _logging_tqdm(base: type, interval_s: float) -> type:
    """A subclass of the hub's tqdm class that logs progress instead of drawing it."""

    class LoggedTqdm(base):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            kwargs["file"] = io.StringIO()  # draw nowhere; the log lines are the display
            kwargs["disable"] = False  # the hub disables bars above INFO; progress lines still help
            super().__init__(*args, **kwargs)
            self._last_log = time.monotonic()

        def update(self, n: float | None = 1) -> bool | None:
            shown = super().update(n)
            now = time.monotonic()
            if now - self._last_log >= interval_s:
                self._last_log = now
                self._report("downloading")
            return shown

        def close(self) -> None:
            if self.n and not getattr(self, "_closed_once", False):
                self._closed_once = True
                self._report("downloaded" if not self.total or self.n >= self.total else "download stopped")
            super().close()

        def _report(self, what: str) -> None:
            fields: dict[str, Any] = {"file": self.desc or "?", "mb": round(self.n / 1e6, 1)}
            if self.total:
                fields["percent"] = round(100.0 * self.n / self.total, 1)
                fields["of_mb"] = round(self.total / 1e6, 1)
            log.info(what, extra={"fields": fields})

    return LoggedTqdm


@contextlib.contextmanager
def download_progress(interval_s: float = PROGRESS_INTERVAL_S, *, force: bool = False) -> Iterator[None]:
    """While inside, hub downloads log their progress (only when stderr is not a terminal, unless ``force``)."""
    if not force and sys.stderr.isatty():
        yield
        return
    try:
        # The module, not the class huggingface_hub.utils re-exports under the same name.
        hub_tqdm = importlib.import_module("huggingface_hub.utils.tqdm")
    except ImportError:  # no hub library, nothing downloads through it
        yield
        return
    original = hub_tqdm.tqdm
    hub_tqdm.tqdm = _logging_tqdm(original, interval_s)
    try:
        yield
    finally:
        hub_tqdm.tqdm = original
