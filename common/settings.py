"""Settings objects: one frozen dataclass per service, validated once.

Declare each knob with :func:`setting` (default, help, accepted range); the
same declaration gives the ``--flag``, the ``REFLEXNAV_<SERVICE>_<NAME>``
environment variable and the validation error, which names the field and
what it accepts::

    @dataclass(frozen=True)
    class FusionSettings(Settings):
        rate_hz: float = setting(10.0, "control loop rate", min=0.1, max=1000)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import typing
from typing import Any, ClassVar, Mapping, Self

_MISSING = dataclasses.MISSING


def setting(
    default: Any,
    help: str,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
) -> Any:
    """A settings field: default, help text and accepted values."""
    meta = {"help": help, "min": min, "max": max, "choices": choices}
    return dataclasses.field(default=default, metadata=meta)


class SettingsError(ValueError):
    """A setting outside what it accepts; the message names the field."""


class Settings:
    """Base for service settings (subclasses are frozen dataclasses).

    A subclass may define ``PRESETS = {"paper": {"field": value, ...}}`` and a
    ``preset`` field: the named preset's values then apply to every field the
    flags, environment or overrides leave unset.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            kind = hints[f.name]
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
                object.__setattr__(self, f.name, value)
            if kind in (int, float) and (isinstance(value, bool) or not isinstance(value, kind)):
                raise SettingsError(f"{f.name}: expected {kind.__name__}, got {value!r}")
            if kind is float and not math.isfinite(value):
                raise SettingsError(f"{f.name}: must be finite, got {value}")
            lo, hi, choices = f.metadata.get("min"), f.metadata.get("max"), f.metadata.get("choices")
            if lo is not None and value < lo:
                raise SettingsError(f"{f.name}: {value} is below the minimum {lo} (accepted: {_range(lo, hi)})")
            if hi is not None and value > hi:
                raise SettingsError(f"{f.name}: {value} is above the maximum {hi} (accepted: {_range(lo, hi)})")
            if choices is not None and value not in choices:
                raise SettingsError(f"{f.name}: {value!r} is not one of {', '.join(map(str, choices))}")
        self.check()

    def check(self) -> None:
        """Rules across fields; subclasses override and raise SettingsError."""

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    # -- command line and environment --------------------------------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser, title: str = "settings") -> None:
        group = parser.add_argument_group(title)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            flag = "--" + f.name.replace("_", "-")
            kind = hints[f.name]
            help_text = f"{f.metadata.get('help', '')} (default: {f.default})"
            if kind is bool:
                group.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
            else:
                choices = f.metadata.get("choices")
                group.add_argument(
                    flag, dest=f.name, type=_parser_for(kind, f.name), default=None, choices=choices, help=help_text
                )

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, env: Mapping[str, str] | None = None, env_prefix: str = "", **overrides: Any
    ) -> Self:
        """Flags over ``<env_prefix><NAME>`` environment variables over defaults."""
        env = os.environ if env is None else env
        hints = typing.get_type_hints(cls)
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            value = getattr(args, f.name, None)
            if value is None and env_prefix:
                raw = env.get(env_prefix + f.name.upper())
                if raw is not None:
                    value = _parser_for(hints[f.name], f.name)(raw)
            if value is not None:
                values[f.name] = value
        values.update(overrides)
        return cls.with_preset(values.pop("preset", None), **values)

    @classmethod
    def with_preset(cls, preset: str | None = None, **values: Any) -> Self:
        """Construct with ``preset``'s values under the explicit ``values``."""
        if preset is None:
            return cls(**values)
        if preset not in cls.PRESETS and preset != "":
            raise SettingsError(f"preset: {preset!r} is not one of {', '.join(cls.PRESETS) or '(none)'}")
        merged = dict(cls.PRESETS.get(preset, {}))
        merged.update(values)
        return cls(preset=preset, **merged)


def _range(lo: float | None, hi: float | None) -> str:
    return f"{'-inf' if lo is None else lo} .. {'inf' if hi is None else hi}"


def _parser_for(kind: Any, name: str) -> Any:
    if kind is bool:
        return _parse_bool
    if kind in (int, float, str):
        return kind
    if typing.get_origin(kind) is tuple:
        (item, *_rest) = typing.get_args(kind)
        return lambda raw: tuple(item(v.strip()) for v in raw.split(",") if v.strip())
    raise TypeError(f"setting {name}: unsupported type {kind}")


def _parse_bool(raw: str) -> bool:
    low = raw.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {raw!r}")
