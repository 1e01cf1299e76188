"""Settings objects: one frozen dataclass per service (and per backend), validated once.

Declare each knob with :func:`setting` (default, help, accepted range); the
same declaration gives the ``--flag``, the ``REFLEXNAV_<SERVICE>_<NAME>``
environment variable and the validation error, which names the field and
what it accepts::

    @dataclass(frozen=True)
    class FusionSettings(Settings):
        rate_hz: float = setting(10.0, "control loop rate", min=0.1, max=1000)

A pluggable part is a :func:`backend` field naming an entry of a
:class:`common.registry.Registry`, paired with a :func:`backend_config` field
that holds the chosen entry's own settings (a Settings dataclass that lives
beside the backend). Every entry's fields become flags under its prefix
(``--owlvit-model``, ``--detic-weights``) and environment variables under
``REFLEXNAV_<SERVICE>_<PREFIX>_<NAME>``; only the chosen entry's are read, and
a flag of another entry is an error that says which choice it belongs to.

Every mistake is a :class:`SettingsError` whose message names the field, the
flag or the environment variable, and what is accepted.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import typing
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Mapping, Self

if TYPE_CHECKING:
    from common.registry import Registry


def setting(
    default: Any,
    help: str,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
    words: Mapping[str, Any] | None = None,
) -> Any:
    """A settings field: default, help text and accepted values.

    ``words`` names special values a flag or variable may spell as a word,
    e.g. ``{"auto": 0}`` lets ``--n-split auto`` mean 0 (the field's own
    rules, such as ``min``, then exempt those values).
    """
    meta = {"help": help, "min": min, "max": max, "choices": choices, "words": dict(words or {})}
    return dataclasses.field(default=default, metadata=meta)


def backend(registry: Registry, default: str, help: str, *, select: Callable[[Any], str] | None = None) -> Any:
    """A field choosing one entry of ``registry`` (its value is the entry's name).

    ``select`` maps the field's value to the entry's name when the value is
    richer than a name (the camera's ``--source uvc:0`` selects ``uvc``); the
    field then takes any value ``select`` accepts (a ValueError is the
    field's error), and no ``choices`` are listed.
    """
    meta = {"help": help, "min": None, "max": None, "registry": registry, "select": select,
            "choices": None if select else registry.names()}
    return dataclasses.field(default=default, metadata=meta)


def backend_config(of: str) -> Any:
    """The settings of the entry chosen by the :func:`backend` field ``of`` (None: that entry's defaults)."""
    return dataclasses.field(default=None, metadata={"config_of": of})


class SettingsError(ValueError):
    """A setting outside what it accepts; the message names the field."""


class Settings:
    """Base for service and backend settings (subclasses are frozen dataclasses).

    A subclass may define ``PRESETS = {"paper": {"field": value, ...}}`` and a
    ``preset`` field: the named preset's values then apply to every field the
    flags, environment or overrides leave unset.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if "config_of" in f.metadata:
                continue
            value = getattr(self, f.name)
            kind = hints[f.name]
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
                object.__setattr__(self, f.name, value)
            if kind in (int, float) and (isinstance(value, bool) or not isinstance(value, kind)):
                raise SettingsError(f"{f.name}: expected {kind.__name__}, got {value!r}")
            if kind is bool and not isinstance(value, bool):
                raise SettingsError(f"{f.name}: expected true or false, got {value!r}")
            if kind is str and not isinstance(value, str):
                raise SettingsError(f"{f.name}: expected a string, got {value!r}")
            if kind is float and not math.isfinite(value):
                raise SettingsError(f"{f.name}: must be finite, got {value}")
            lo, hi, choices = f.metadata.get("min"), f.metadata.get("max"), f.metadata.get("choices")
            if value in (f.metadata.get("words") or {}).values():
                continue  # a named special value (auto, ...): the field's check() gives it its meaning
            if lo is not None and value < lo:
                raise SettingsError(f"{f.name}: {value} is below the minimum {lo} (accepted: {_range(lo, hi)})")
            if hi is not None and value > hi:
                raise SettingsError(f"{f.name}: {value} is above the maximum {hi} (accepted: {_range(lo, hi)})")
            if choices is not None and value not in choices:
                raise SettingsError(f"{f.name}: {value!r} is not one of {', '.join(map(str, choices))}")
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if "config_of" in f.metadata:
                self._settle_config(f)
        self.check()

    def _settle_config(self, f: dataclasses.Field) -> None:
        """Fill a backend_config field with the chosen entry's defaults, or check the one given."""
        entry = self.chosen(f.metadata["config_of"])
        config = getattr(self, f.name)
        if config is None:
            object.__setattr__(self, f.name, entry.config())
        elif not isinstance(config, entry.config):
            raise SettingsError(
                f"{f.name}: a {type(config).__name__} does not configure "
                f"{f.metadata['config_of']} {entry.name!r} (it takes a {entry.config.__name__})"
            )

    def chosen(self, field_name: str) -> Any:
        """The registry entry (:class:`common.registry.Backend`) the backend field ``field_name`` selects."""
        meta = _field(type(self), field_name).metadata
        return meta["registry"][_selected(meta, field_name, getattr(self, field_name))]

    def check(self) -> None:
        """Rules across fields; subclasses override and raise SettingsError."""

    def check_places(self, namespace: str) -> None:
        """What the settings name outside the process (a file to write), checked once the robot namespace is
        known, before the service connects; subclasses override and raise SettingsError naming the setting."""

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    # -- command line and environment --------------------------------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser, title: str = "settings", *, prefix: str = "") -> None:
        """One flag per field (``--<prefix>-<field>``), and one group per entry of every backend field."""
        group = parser.add_argument_group(title)
        hints = typing.get_type_hints(cls)
        backends = []
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if "config_of" in f.metadata:
                continue
            flag, dest = _flag(prefix, f.name), _dest(prefix, f.name)
            kind = hints[f.name]
            help_text = f"{f.metadata.get('help', '')} (default: {f.default})"
            if kind is bool:
                group.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text)
            else:
                choices = f.metadata.get("choices")
                metavar = "{" + ",".join(map(str, choices)) + "}" if choices else f.name.upper()
                words = f.metadata.get("words") or {}
                if words:
                    metavar = "{" + ",".join([kind.__name__.upper(), *words]) + "}"
                group.add_argument(
                    flag, dest=dest, type=_flag_parser(kind, flag, choices, words), default=None, metavar=metavar,
                    help=help_text,
                )  # fmt: skip
            if "registry" in f.metadata:
                backends.append(f)
        for f in backends:
            for entry in f.metadata["registry"]:
                title = f"{f.name} {entry.name}" + (f": {entry.help}" if entry.help else "")
                entry.config.add_arguments(parser, title, prefix=entry.flag_prefix)

    @classmethod
    def from_args(
        cls,
        args: argparse.Namespace,
        env: Mapping[str, str] | None = None,
        env_prefix: str = "",
        *,
        prefix: str = "",
        **overrides: Any,
    ) -> Self:
        """Flags over ``<env_prefix><NAME>`` environment variables over presets over defaults."""
        env = os.environ if env is None else env
        values = cls._values(args, env, env_prefix, prefix)
        values.update(overrides)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if "config_of" not in f.metadata or f.name in overrides:
                continue
            choice_field = f.metadata["config_of"]
            meta = _field(cls, choice_field).metadata
            choice = values.get(choice_field, _field(cls, choice_field).default)
            preset = values.get("preset")
            if choice_field not in values and preset:
                choice = cls.PRESETS.get(preset, {}).get(choice_field, choice)
            chosen = meta["registry"][_selected(meta, choice_field, choice)]
            for entry in meta["registry"]:
                if entry is not chosen:
                    _refuse_flags_of(entry, args, f"--{choice_field.replace('_', '-')} {entry.name}", chosen.name)
            try:
                values[f.name] = chosen.config.from_args(
                    args, env, env_prefix + chosen.flag_prefix.replace("-", "_").upper() + "_", prefix=chosen.flag_prefix
                )
            except SettingsError as exc:
                raise SettingsError(_as_flag(chosen, str(exc))) from None
        return cls.with_preset(values.pop("preset", None), **values)

    @classmethod
    def _values(cls, args: argparse.Namespace, env: Mapping[str, str], env_prefix: str, prefix: str) -> dict[str, Any]:
        hints = typing.get_type_hints(cls)
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if "config_of" in f.metadata:
                continue
            value = getattr(args, _dest(prefix, f.name), None)
            if value is None and env_prefix:
                var = env_prefix + f.name.upper()
                raw = env.get(var)
                if raw is not None:
                    value = _parse_env(hints[f.name], var, raw, f.metadata.get("choices"), f.metadata.get("words"))
            if value is not None:
                values[f.name] = value
        return values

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


def _field(cls: type, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(name)


def _selected(meta: Mapping[str, Any], name: str, value: Any) -> str:
    """The registry entry name a backend field's ``value`` selects; SettingsError when none."""
    registry, select = meta["registry"], meta.get("select")
    if select is not None:
        try:
            value = select(value)
        except ValueError as exc:
            raise SettingsError(f"{name}: {exc}") from None
    if value not in registry:
        raise SettingsError(f"{name}: {value!r} is not one of {', '.join(registry.names())}")
    return value


def _refuse_flags_of(entry: Any, args: argparse.Namespace, belongs: str, chosen: str) -> None:
    for f in dataclasses.fields(entry.config):
        if getattr(args, _dest(entry.flag_prefix, f.name), None) is not None:
            raise SettingsError(f"{_flag(entry.flag_prefix, f.name)}: applies to {belongs}, not to {chosen}")


def _as_flag(entry: Any, message: str) -> str:
    """``"model: no such folder"`` of a backend's config as ``"--owlvit-model: no such folder"``."""
    name, sep, rest = message.partition(":")
    if sep and name in {f.name for f in dataclasses.fields(entry.config)}:
        return f"{_flag(entry.flag_prefix, name)}:{rest}"
    return message


def _flag(prefix: str, name: str) -> str:
    return "--" + (f"{prefix}-" if prefix else "") + name.replace("_", "-")


def _dest(prefix: str, name: str) -> str:
    return (prefix.replace("-", "_") + "__" if prefix else "") + name


def _range(lo: float | None, hi: float | None) -> str:
    return f"{'-inf' if lo is None else lo} .. {'inf' if hi is None else hi}"


def _describe_kind(kind: Any, choices: tuple[Any, ...] | None) -> str:
    if choices:
        return "one of " + ", ".join(map(str, choices))
    if kind is bool:
        return "true or false (1/0, yes/no, on/off)"
    if typing.get_origin(kind) is tuple:
        return "comma-separated values"
    return {int: "an integer", float: "a number", str: "text"}.get(kind, str(kind))


def _converter(kind: Any) -> Callable[[str], Any]:
    if kind is bool:
        return parse_bool
    if kind in (int, float, str):
        return kind
    if typing.get_origin(kind) is tuple:
        (item, *_rest) = typing.get_args(kind)
        return lambda raw: tuple(item(v.strip()) for v in raw.split(",") if v.strip())
    raise TypeError(f"unsupported settings type {kind}")


def _flag_parser(
    kind: Any, flag: str, choices: tuple[Any, ...] | None, words: Mapping[str, Any] | None = None
) -> Callable[[str], Any]:
    convert = _converter(kind)
    words = dict(words or {})

    def parse(raw: str) -> Any:
        if raw.strip().lower() in words:
            return words[raw.strip().lower()]
        try:
            value = convert(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{raw!r} is not {_describe_kind(kind, choices)}") from None
        if choices is not None and value not in choices:
            raise argparse.ArgumentTypeError(f"{raw!r} is not {_describe_kind(kind, choices)}")
        _refuse_spelled_sentinel(raw, value, words)
        return value

    parse.__name__ = _describe_kind(kind, None)  # argparse names the type in some messages
    return parse


def _refuse_spelled_sentinel(raw: str, value: Any, words: Mapping[str, Any]) -> None:
    """A special value is spelled as its word (``auto``), never as the number that stands for it."""
    for word, special in words.items():
        if value == special and not isinstance(value, bool):
            raise argparse.ArgumentTypeError(f"{raw!r} is out of range; for the special value write {word!r}")


def _parse_env(
    kind: Any, var: str, raw: str, choices: tuple[Any, ...] | None, words: Mapping[str, Any] | None = None
) -> Any:
    if raw.strip().lower() in (words or {}):
        return (words or {})[raw.strip().lower()]
    try:
        value = _converter(kind)(raw)
    except ValueError:
        what = _describe_kind(kind, choices) + (f" or {', '.join(words)}" if words else "")
        raise SettingsError(f"environment variable {var}={raw!r}: expected {what}") from None
    if choices is not None and value not in choices:
        raise SettingsError(f"environment variable {var}={raw!r}: expected {_describe_kind(kind, choices)}")
    try:
        _refuse_spelled_sentinel(raw, value, words or {})
    except argparse.ArgumentTypeError as exc:
        raise SettingsError(f"environment variable {var}: {exc}") from None
    return value


def parse_bool(raw: str) -> bool:
    low = raw.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected a boolean, got {raw!r}")
