"""Recipe configuration: a YAML file with every knob, ``key.sub=value`` overrides, typed validation.

A recipe declares a *schema*, a nested dict mirroring the YAML whose leaves are :class:`Field`\\ s;
:func:`load_config` reads the file, applies the overrides, checks that every key is known and present,
coerces and range-checks every value, and returns a :class:`Config` (a dict with attribute access).
Any problem raises :class:`ConfigError` naming the dotted key and what is allowed, before any work
starts. Override values are parsed as YAML (``lr=0.01``, ``model.hidden=[64,64]``, ``figures=false``);
``1e-4`` (which PyYAML reads as a string) is accepted for float fields.

A section that configures a dataclass of the package (the env's ``TaskConfig`` parts, the critic's
``CriticConfig``) is not declared a second time: :func:`dataclass_fields` derives its leaves (kinds,
lengths, null) from the dataclass's fields, and :func:`build` constructs the dataclass from the
validated values, so that the dataclass's own checks are the only ones, their ``ValueError`` re-raised
as a :class:`ConfigError` naming the config key of the value refused.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml

_T = TypeVar("_T")


class ConfigError(ValueError):
    """A bad config file, key or value (the message names the key)."""


@dataclass(frozen=True)
class Field:
    """One config value's type and allowed values.

    Args:
        kind: ``int``, ``float``, ``bool``, ``str`` or ``list``.
        low, high: inclusive numeric bounds (of the value, or of every list item).
        gt: exclusive lower bound (e.g. ``gt=0`` for "> 0").
        choices: allowed values.
        item: item kind of a list (``int``, ``float``, ``str``).
        length: exact list length; ``min_length``: minimum.
        nullable: ``None`` (YAML ``null``) allowed.
        help: what the knob does (shown in errors).
    """

    kind: type
    low: float | None = None
    high: float | None = None
    gt: float | None = None
    choices: tuple[Any, ...] | None = None
    item: type | None = None
    length: int | None = None
    min_length: int = 0
    nullable: bool = False
    help: str = ""

    def describe(self) -> str:
        parts = [self.kind.__name__ if self.item is None else f"list of {self.item.__name__}"]
        if self.choices is not None:
            parts.append(f"one of {list(self.choices)}")
        if self.gt is not None:
            parts.append(f"> {self.gt}")
        if self.low is not None:
            parts.append(f">= {self.low}")
        if self.high is not None:
            parts.append(f"<= {self.high}")
        if self.length is not None:
            parts.append(f"length {self.length}")
        elif self.min_length:
            parts.append(f"length >= {self.min_length}")
        if self.nullable:
            parts.append("or null")
        return ", ".join(parts)


class Section(dict):
    """A schema section (``{name: Field or section}``) with ``checks`` run on its validated values by
    :func:`validate`, each called as ``check(section, prefix)`` (``prefix``: the section's dotted key and a dot)
    and raising :class:`ConfigError` naming the key it refuses."""

    def __init__(self, fields: Mapping[str, Any], *checks: Callable[[Config, str], Any]):
        super().__init__(fields)
        self.checks = checks


class Config(dict):
    """A nested dict whose keys also read as attributes (``cfg.full.lr``)."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError as err:
            raise AttributeError(f"config has no key {name!r} (keys: {sorted(self)})") from err

    def to_dict(self) -> dict[str, Any]:
        """A plain nested ``dict`` copy (for YAML / JSON dumps)."""
        return {k: v.to_dict() if isinstance(v, Config) else v for k, v in self.items()}


def _coerce_scalar(value: Any, kind: type, key: str, field: Field) -> Any:
    def fail(why: str) -> ConfigError:
        return ConfigError(f"config key {key!r}: {why} (got {value!r}; allowed: {field.describe()})")

    if kind is bool:
        if isinstance(value, bool):
            return value
        raise fail("expected true or false")
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise fail("expected an integer")
        return value
    if kind is float:
        if isinstance(value, bool):
            raise fail("expected a number")
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise fail("expected a number") from None
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise fail("expected a finite number")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise fail("expected a string")
        return value
    raise ConfigError(f"config key {key!r}: unsupported field kind {kind!r}")


def _check_range(value: Any, key: str, field: Field, original: Any) -> None:
    def fail(why: str) -> ConfigError:
        return ConfigError(f"config key {key!r}: {why} (got {original!r}; allowed: {field.describe()})")

    if field.choices is not None and value not in field.choices:
        raise fail("not an allowed value")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if field.gt is not None and not value > field.gt:
            raise fail(f"must be > {field.gt}")
        if field.low is not None and value < field.low:
            raise fail(f"must be >= {field.low}")
        if field.high is not None and value > field.high:
            raise fail(f"must be <= {field.high}")


def validate_value(value: Any, field: Field, key: str) -> Any:
    """The value coerced to ``field``'s kind; :class:`ConfigError` naming ``key`` if not allowed."""
    if value is None:
        if field.nullable:
            return None
        raise ConfigError(f"config key {key!r}: a value is required (allowed: {field.describe()})")
    if field.kind is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config key {key!r}: expected a list (got {value!r}; allowed: {field.describe()})")
        if field.length is not None and len(value) != field.length:
            raise ConfigError(f"config key {key!r}: expected {field.length} items, got {len(value)}")
        if len(value) < field.min_length:
            raise ConfigError(f"config key {key!r}: expected at least {field.min_length} items, got {len(value)}")
        item_kind = field.item if field.item is not None else str
        items = [_coerce_scalar(v, item_kind, f"{key}[{i}]", field) for i, v in enumerate(value)]
        for i, v in enumerate(items):
            _check_range(v, f"{key}[{i}]", field, value)
        return items
    coerced = _coerce_scalar(value, field.kind, key, field)
    _check_range(coerced, key, field, value)
    return coerced


def validate(raw: Mapping[str, Any], schema: Mapping[str, Any], prefix: str = "") -> Config:
    """Check ``raw`` against ``schema`` (nested dicts of :class:`Field`) and return a :class:`Config`."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"config key {prefix.rstrip('.') or '<root>'!r}: expected a mapping, got {raw!r}")
    unknown = sorted(set(raw) - set(schema))
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {[prefix + k for k in unknown]}; valid keys here: {sorted(schema)}"
        )
    out = Config()
    for name, spec in schema.items():
        key = prefix + name
        if name not in raw:
            raise ConfigError(f"config key {key!r} is missing")
        if isinstance(spec, Mapping):
            out[name] = validate(raw[name], spec, key + ".")
        else:
            out[name] = validate_value(raw[name], spec, key)
    for check in getattr(schema, "checks", ()):
        check(out, prefix)
    return out


def apply_overrides(raw: dict[str, Any], overrides: Iterable[str], schema: Mapping[str, Any]) -> dict[str, Any]:
    """Apply ``key.sub=value`` strings to the nested dict ``raw`` (in place) and return it."""
    for text in overrides:
        if "=" not in text:
            raise ConfigError(f"override {text!r} must look like key.sub=value")
        dotted, value_text = text.split("=", 1)
        parts = dotted.strip().split(".")
        node, spec = raw, schema
        for depth, part in enumerate(parts):
            key = ".".join(parts[: depth + 1])
            if not isinstance(spec, Mapping) or part not in spec:
                valid = sorted(spec) if isinstance(spec, Mapping) else []
                raise ConfigError(f"unknown config key {key!r} in override {text!r}; valid keys here: {valid}")
            spec = spec[part]
            if depth < len(parts) - 1:
                if isinstance(spec, Field):
                    raise ConfigError(f"config key {key!r} is a value, not a section (override {text!r})")
                node = node.setdefault(part, {})
            else:
                if isinstance(spec, Mapping):
                    raise ConfigError(f"config key {key!r} is a section; override one of {sorted(spec)}")
                try:
                    node[part] = yaml.safe_load(value_text) if value_text.strip() else None
                except yaml.YAMLError as err:
                    raise ConfigError(f"config key {key!r}: cannot parse {value_text!r}: {err}") from None
    return raw


def load_config(path: str | Path, schema: Mapping[str, Any], overrides: Iterable[str] = ()) -> Config:
    """Read the YAML file at ``path``, apply ``overrides`` (``key.sub=value``), validate against ``schema``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as err:
        raise ConfigError(f"config file {str(path)!r} is not a UTF-8 text (YAML) file ({err.reason} at byte "
                          f"{err.start})") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {err}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping at the top level")
    apply_overrides(raw, overrides, schema)
    return validate(raw, schema)



def _field_of(kind: Any, help: str, where: str) -> Field:
    """The :class:`Field` of a dataclass field annotated ``kind`` (scalars; tuples of them; ``X | None``)."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return dataclasses.replace(_field_of(rest[0], help, where), nullable=True)
    if kind in (int, float, bool, str):
        return Field(kind, help=help)
    if typing.get_origin(kind) is tuple and args:
        items = set(args) - {Ellipsis}
        if len(items) == 1 and next(iter(items)) in (int, float, str):
            length = None if Ellipsis in args else len(args)
            return Field(list, item=next(iter(items)), length=length, help=help)
    raise TypeError(f"{where}: no config field for the type {kind!r}")


def dataclass_fields(cls: type, names: Mapping[str, str] | Iterable[str], **help: str) -> dict[str, Field]:
    """Schema leaves ``{config key: Field}`` for fields of the dataclass ``cls``: ``names`` maps each config key
    to its field (an iterable: the same names), ``help`` gives a key's help text.

    The kind comes from the field's type (``float``, ``int``, ``bool``, ``str``; a tuple of one of them -> a
    list, of that length when fixed; ``| None`` -> null allowed); the allowed values are left to ``cls``
    itself, checked by :func:`build`.
    """
    names = dict(names) if isinstance(names, Mapping) else {n: n for n in names}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(names.values()) - set(hints))
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {unknown}")
    return {key: _field_of(hints[name], help.get(key, ""), f"{cls.__name__}.{name}") for key, name in names.items()}


def build(cls: type[_T], section: Mapping[str, Any], names: Mapping[str, str] | Iterable[str], prefix: str = "",
          **fixed: Any) -> _T:
    """The dataclass ``cls`` of the config keys ``names`` of ``section`` (as :func:`dataclass_fields`: a mapping
    config key -> field, or the same names) and the fields ``fixed``; lists become tuples.

    A value ``cls`` refuses raises :class:`ConfigError` naming its dotted key (``prefix`` + key): the key whose
    value ``cls`` refuses on its own, or all of them for a refused combination.
    """
    names = dict(names) if isinstance(names, Mapping) else {n: n for n in names}

    def make(keys: Iterable[str]) -> _T:
        values = {names[k]: tuple(section[k]) if isinstance(section[k], list) else section[k] for k in keys}
        return cls(**values, **fixed)

    try:
        return make(names)
    except (ValueError, TypeError) as err:
        alone = []
        for key in names:
            try:
                make([key])
            except (ValueError, TypeError):
                alone.append(prefix + key)
        named = alone or [prefix + key for key in names]
        where = f"config key {named[0]!r}" if len(named) == 1 else f"config keys {named}"
        raise ConfigError(f"{where}: {err}") from None


def dataclass_section(cls: type, names: Mapping[str, str] | Iterable[str], more: Mapping[str, Any] | None = None,
                      **help: str) -> Section:
    """A section of the keys ``more`` then the keys ``names`` that are fields of the dataclass ``cls``
    (:func:`dataclass_fields`); validating it builds ``cls`` from them (:func:`build`), so ``cls``'s own checks
    are the section's."""
    return Section({**(more or {}), **dataclass_fields(cls, names, **help)}, builds(cls, names))


def builds(cls: type, names: Mapping[str, str] | Iterable[str]) -> Callable[[Config, str], Any]:
    """A :class:`Section` check building ``cls`` from the section's keys ``names`` (:func:`build`)."""
    names = dict(names) if isinstance(names, Mapping) else list(names)
    return lambda section, prefix: build(cls, section, names, prefix)
