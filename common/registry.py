"""One shape for every pluggable part: a registry from a name to a backend.

Camera sources, detectors, CLIP loaders and base links are each a
:class:`Registry`. An entry names

* its **configuration**: a small :class:`common.settings.Settings` dataclass
  that lives beside the backend (``configuration_<name>.py``, the way
  lerobot keeps ``configuration_opencv.py`` beside ``camera_opencv.py``) and
  imports nothing heavy, so ``--help`` lists every backend's flags cheaply;
* its **factory**: ``"module:callable"``, imported only when the backend is
  built, so torch, transformers, detectron2 or rosbags are loaded by the one
  backend that needs them.

A service's settings select an entry with :func:`common.settings.backend`;
the chosen entry's configuration is parsed from ``--<prefix>-<field>`` flags
and ``REFLEXNAV_<SERVICE>_<PREFIX>_<FIELD>`` variables and handed to the
factory together with whatever the service shares with every backend. No
backend imports its service's settings.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable, Iterator


@dataclass(frozen=True)
class Backend:
    """One registered backend."""

    name: str
    #: The backend's own settings (a frozen common.settings.Settings dataclass).
    config: type
    #: ``"package.module:callable"`` building the backend from its config (and service context).
    factory: str
    #: One line for ``--help``.
    help: str = ""
    #: Flag prefix of the config's fields (``--<prefix>-<field>``); the name by default.
    prefix: str = ""

    @property
    def flag_prefix(self) -> str:
        return (self.prefix or self.name).replace("_", "-")

    def load(self) -> Callable[..., Any]:
        """Import and return the factory (heavy imports happen here, not at registration)."""
        module, _, attr = self.factory.partition(":")
        return getattr(importlib.import_module(module), attr)


class Registry:
    """Named backends of one part (``what``: "detector", "camera source", ...)."""

    def __init__(self, what: str) -> None:
        self.what = what
        self._entries: dict[str, Backend] = {}

    def add(self, name: str, config: type, factory: str, help: str = "", prefix: str = "") -> Backend:
        if name in self._entries:
            raise ValueError(f"{self.what} {name!r} is registered twice")
        entry = Backend(name, config, factory, help, prefix)
        self._entries[name] = entry
        return entry

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[Backend]:
        return iter(self._entries.values())

    def __getitem__(self, name: str) -> Backend:
        try:
            return self._entries[name]
        except KeyError:
            raise KeyError(f"unknown {self.what} {name!r}; known: {', '.join(self._entries)}") from None

    def build(self, name: str, config: Any, *args: Any, **kwargs: Any) -> Any:
        """``factory(config, *args, **kwargs)`` of backend ``name``."""
        entry = self[name]
        if not isinstance(config, entry.config):
            raise TypeError(f"{self.what} {name!r} takes a {entry.config.__name__}, got {type(config).__name__}")
        return entry.load()(config, *args, **kwargs)
