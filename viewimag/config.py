"""Typed configuration dataclasses on the command line: one flag per field, nested with dots.

``add_flags(parser, EnvConfig)`` adds ``--task``, ``--image-size``, ``--render.shadows`` ...;
``from_args(EnvConfig, args)`` builds the dataclass back, so a flag's type is the field's type.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing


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
