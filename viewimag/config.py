"""Typed configuration dataclasses on the command line: one flag per field, nested with dots.

``add_flags(parser, EnvConfig)`` adds ``--task``, ``--image-size``, ``--render.shadows`` ...;
``from_args(EnvConfig, args)`` builds the dataclass back, so a flag's type is the field's type.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing

from viewimag.errors import UserError


def _fields(cls, prefix: str = ""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            yield from _fields(kind, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, kind, f


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got '{text}'")


def add_flags(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    defaults = cls()
    for name, kind, _ in _fields(cls):
        if name in skip:
            continue
        default = defaults
        for part in name.split("."):
            default = getattr(default, part)
        flag = "--" + name.replace("_", "-")
        parse = _parse_bool if kind is bool else kind
        parser.add_argument(flag, dest=name, type=parse, default=None, metavar=kind.__name__.upper(),
                            help=f"(default: {default})")


def from_args(cls, args: argparse.Namespace, **fixed):
    """An instance of ``cls`` with every flag that was given on the command line applied."""
    obj = cls(**fixed)
    for name, _, _ in _fields(cls):
        value = getattr(args, name, None)
        if value is None:
            continue
        target, *path = [obj, *name.split(".")]
        for part in path[:-1]:
            target = getattr(target, part)
        setattr(target, path[-1], value)
    return obj


def _coerce(kind, text: str, key: str):
    try:
        if kind is bool:
            return _parse_bool(text)
        if typing.get_origin(kind) is tuple:
            value = json.loads(text)
            return tuple(tuple(v) if isinstance(v, list) else v for v in value)
        return kind(text)
    except (ValueError, TypeError, argparse.ArgumentTypeError) as e:
        name = getattr(kind, "__name__", str(kind))
        raise UserError(f"{key}={text}: expected a value of type {name} ({e})") from None


def apply_overrides(obj, overrides: list[str]):
    """Apply ``key=value`` overrides (``model.hidden=32``) to a config dataclass, checking keys and types."""
    known = {name: kind for name, kind, _ in _fields(type(obj))}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise UserError(f"override '{item}' is not key=value")
        head, _, entry = key.rpartition(".")
        if key not in known and not (entry and known.get(head) is dict):
            raise UserError(f"unknown config key '{key}'; valid: {', '.join(sorted(known))}")
        target, *path = [obj, *key.split(".")]
        for part in path[:-1]:
            target = getattr(target, part)
        if key in known:
            setattr(target, path[-1], _coerce(known[key], text, key))
            continue
        try:  # one entry of a free-form dict field (synthesis.options.samples=48): JSON, else text
            target[entry] = json.loads(text)
        except ValueError:
            target[entry] = text
    return obj


def apply_settings(obj, settings: dict):
    """Apply typed settings ``{"model.hidden": 32, ...}`` (a preset's or a budget's) to a config dataclass, checking
    keys and types as ``apply_overrides`` does for text."""
    known = {name: kind for name, kind, _ in _fields(type(obj))}
    for key, value in settings.items():
        if key not in known:
            raise UserError(f"unknown config key '{key}'; valid: {', '.join(sorted(known))}")
        kind = known[key]
        if typing.get_origin(kind) is tuple and isinstance(value, list | tuple):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        elif kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        elif isinstance(kind, type) and not isinstance(value, kind) or kind is int and isinstance(value, bool):
            raise UserError(f"{key}={value!r}: expected a value of type {getattr(kind, '__name__', kind)}")
        target, *path = [obj, *key.split(".")]
        for part in path[:-1]:
            target = getattr(target, part)
        setattr(target, path[-1], value)
    return obj


def flat(obj, prefix: str = "") -> dict:
    """``{"agent.model.lr": 0.0006, ...}`` of a config dataclass or of its ``asdict`` form."""
    items = dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
    out = {}
    for key, value in items.items():
        if isinstance(value, dict):
            out |= flat(value, f"{prefix}{key}.")
        else:
            out[prefix + key] = list(value) if isinstance(value, tuple) else value
    return out


def from_dict(cls, values: dict):
    """Rebuild a (nested) config dataclass from its ``asdict`` form, e.g. a saved ``config.yaml``."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        kind, value = hints[f.name], values[f.name]
        if dataclasses.is_dataclass(kind):
            value = from_dict(kind, value)
        elif typing.get_origin(kind) is tuple:
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[f.name] = value
    return cls(**kwargs)


def with_added_defaults(saved: dict, now: dict, defaults: dict) -> dict:
    """A saved flat config with the keys it lacks (added to the dataclass since) at their defaults."""
    return {k: saved.get(k, defaults.get(k)) for k in set(saved) | set(now)}


def config_changes(saved: dict, now: dict, defaults: dict, allowed: tuple[str, ...] = ()) -> str:
    """The settings (flat configs) a run would change on resuming, as "key (run: a, now: b), ..."; "" if none.
    Keys the saved config lacks count at their defaults; ``allowed`` keys may change."""
    saved = with_added_defaults(saved, now, defaults)
    changed = [k for k in sorted(saved) if saved[k] != now.get(k) and k not in allowed]
    return ", ".join(f"{k} (run: {saved.get(k)!r}, now: {now.get(k)!r})" for k in changed[:6])


def check_unchanged(saved: dict, cfg, allowed: tuple[str, ...], where: str) -> None:
    """Refuse to resume the run at ``where`` with ``cfg`` (a config dataclass) if it differs from ``saved``, the
    run's own config (a nested dict), in more than the ``allowed`` keys."""
    diffs = config_changes(flat(saved), flat(cfg), flat(type(cfg)()), allowed)
    if diffs:
        raise UserError(f"{where} holds a run with another config: {diffs}; resume it with its own config "
                        "or choose another directory")
