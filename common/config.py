"""Typed configuration from three layers: a TOML file, ``FEDVRU_*`` environment variables, flags.

Each setting is a field of a frozen dataclass whose ``help`` metadata is also its ``--help``
text, so there is one place that names, types, documents and defaults a setting. Later
layers win: defaults < file < environment < flags. The caller's objects are never mutated.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

ENV_PREFIX = "FEDVRU_"

T = TypeVar("T")


class ConfigError(ValueError):
    """A setting is unknown, of the wrong type or out of range; the message names it."""


def setting(default: Any, help: str) -> Any:
    """A dataclass field carrying its documentation."""
    return dataclasses.field(default=default, metadata={"help": help})


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _env_name(name: str) -> str:
    return ENV_PREFIX + name.upper()


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _base_type(annotation: Any) -> tuple[Any, bool]:
    """The non-None member of ``X | None`` and whether None is allowed."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(members) != 1:
            raise TypeError(f"unsupported setting type {annotation!r}")
        return members[0], True
    return annotation, False


def _coerce(name: str, annotation: Any, value: Any) -> Any:
    """Convert a file, environment or flag value to the field's type, or raise ConfigError."""
    base, optional = _base_type(annotation)
    if value is None or (optional and isinstance(value, str) and value.strip().lower() in {"", "none"}):
        if optional:
            return None
        raise ConfigError(f"setting {name!r} needs a value")
    try:
        if typing.get_origin(base) is Literal:
            choices = typing.get_args(base)
            if value not in choices:
                raise ConfigError(f"setting {name!r} is {value!r}; choose one of {', '.join(map(str, choices))}")
            return value
        if base is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in {"1", "true", "yes", "on"}:
                return True
            if text in {"0", "false", "no", "off"}:
                return False
            raise ConfigError(f"setting {name!r} is {value!r}, not a boolean")
        if base is int and isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"setting {name!r} is {value!r}, not an integer")
        if base in (int, float) and isinstance(value, bool):
            raise ConfigError(f"setting {name!r} is {value!r}, not a number")
        return base(value)
    except (TypeError, ValueError) as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"setting {name!r} is {value!r}, not a valid {getattr(base, '__name__', base)}") from None


def add_config_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add one flag per field of ``cls``; unset flags stay None so lower layers show through."""
    hints = _field_types(cls)
    group = parser.add_argument_group(f"{cls.__name__} settings (file key, {ENV_PREFIX}NAME variable or flag)")
    for field in dataclasses.fields(cls):
        base, _ = _base_type(hints[field.name])
        help_text = f"{field.metadata.get('help', '')} (default: {field.default}; env {_env_name(field.name)})"
        if typing.get_origin(base) is Literal:
            group.add_argument(_flag(field.name), dest=field.name, choices=typing.get_args(base), default=None, help=help_text)
        elif base is bool:
            group.add_argument(
                _flag(field.name), dest=field.name, action=argparse.BooleanOptionalAction, default=None, help=help_text
            )
        else:
            group.add_argument(_flag(field.name), dest=field.name, default=None, metavar=field.name.upper(), help=help_text)


def add_setting_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, name: str) -> None:
    """A flag for one field of ``cls`` with the field's type, choices, default and help, for commands that
    pass a few settings through (``simulate``, the benchmarks) rather than layering files and environment."""
    field = cls.__dataclass_fields__[name]
    base, _ = _base_type(_field_types(cls)[name])
    help_text = f"{field.metadata['help']} (default: {field.default})"
    if typing.get_origin(base) is Literal:
        parser.add_argument(_flag(name), dest=name, choices=typing.get_args(base), default=field.default, help=help_text)
    elif base is bool:
        parser.add_argument(_flag(name), dest=name, action=argparse.BooleanOptionalAction, default=field.default, help=help_text)
    else:
        parser.add_argument(_flag(name), dest=name, type=base, default=field.default, metavar=name.upper(), help=help_text)


def read_config_file(path: Path, section: str) -> dict[str, Any]:
    """The ``[section]`` table of a TOML file (a file without tables is one section)."""
    try:
        with path.open("rb") as handle:
            document = tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config file {path} is not valid TOML: {error}") from None
    table = document.get(section, document)
    if not isinstance(table, dict):
        raise ConfigError(f"config file {path}: [{section}] is not a table")
    return {k: v for k, v in table.items() if not isinstance(v, dict)}


def load_config(
    cls: type[T],
    *,
    file_values: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
    flag_values: Mapping[str, Any] | None = None,
) -> T:
    """Build ``cls`` from defaults, then file, environment and flags (later wins)."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    merged: dict[str, Any] = {}
    unknown = sorted(set(file_values or {}) - names)
    if unknown:
        raise ConfigError(f"unknown setting(s) in config file: {', '.join(unknown)}")
    merged.update(file_values or {})
    environ = os.environ if environ is None else environ
    for name in names:
        if _env_name(name) in environ:
            merged[name] = environ[_env_name(name)]
    for name, value in (flag_values or {}).items():
        if name in names and value is not None:
            merged[name] = value
    values = {name: _coerce(name, hints[name], value) for name, value in merged.items()}
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(str(error)) from None


def config_from_args(cls: type[T], args: argparse.Namespace, section: str) -> T:
    """The usual CLI path: ``--config FILE`` (optional), environment, then flags."""
    config_path: Path | None = getattr(args, "config", None)
    file_values = read_config_file(Path(config_path), section) if config_path else None
    return load_config(cls, file_values=file_values, flag_values=vars(args))


def require(condition: bool, message: str) -> None:
    """Validation helper for ``__post_init__``: raise ConfigError(message) unless condition."""
    if not condition:
        raise ConfigError(message)
