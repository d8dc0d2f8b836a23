"""Command-line options declared once, on the config dataclasses they set.

A config field that a user may set from the command line is declared with :func:`option`: its
default, its one-line help and, where the flag is not the field's name, its flag. The command line
(:mod:`narrowpass.cli`) generates each subcommand's options from its config with
:func:`add_options` and builds the config back from the parsed arguments with :func:`build`, so the
option's name, type, choices, default and doc live in one place, and the config's own validation
(``__post_init__``) is the only home of its rules, for the Python API and the command line alike.

Types come from the annotations: ``int``, ``float``, ``str``, ``bool`` (``--x`` / ``--no-x``),
``Literal[...]`` (choices), ``X | None`` (default ``None``), ``tuple[int, int]`` (two values).
A field whose type is itself a config dataclass is nested: its options are added beside the
parent's (flattened), and a flag that several nested fields share (``--seed``) sets all of them.

    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Demo:
    ...     samples_per_problem: int = option(64, "proposal samples per problem", flag="--samples")
    >>> import argparse; p = argparse.ArgumentParser(); _ = add_options(p, Demo)
    >>> build(Demo, p.parse_args(["--samples", "8"]))
    Demo(samples_per_problem=8)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Literal


def option(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | None = None,  # noqa: A002
           aliases: tuple[str, ...] = (), metavar: str | None = None, parse: Callable[[str], Any] | None = None,
           default_factory: Any = dataclasses.MISSING, cli: bool = True) -> Any:
    """A dataclass field that is also a command-line option (see the module docstring).

    ``flag`` replaces the default ``--field-name``; ``aliases`` are further flags; ``parse`` turns
    the typed text into the value (instead of the annotation's type); ``cli=False`` documents a
    field that the command line does not offer."""
    metadata = {"help": help, "flag": flag, "aliases": tuple(aliases), "metavar": metavar, "parse": parse, "cli": cli}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def nested(config: type, help: str = "") -> Any:  # noqa: A002
    """A field holding another config (its default instance); its options join the parent's."""
    return dataclasses.field(default_factory=config, metadata={"help": help, "nested": True, "cli": True})


@dataclasses.dataclass(frozen=True)
class OptionSpec:
    """One generated option: its flag(s) and the config fields (dotted paths) it sets."""

    flag: str
    dest: str
    paths: tuple[str, ...]
    kind: Any
    default: Any
    help: str


def _fields(config: type, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field, Any]]:
    """``(dotted path, field, resolved type)`` of every command-line field of ``config``, nested ones flattened."""
    hints = typing.get_type_hints(config)
    for f in dataclasses.fields(config):
        if not f.metadata.get("cli", False):
            continue
        if f.metadata.get("nested"):
            yield from _fields(hints[f.name], f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f, hints[f.name]


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def flag_of(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def specs(config: type, skip: tuple[str, ...] = ()) -> list[OptionSpec]:
    """The options of ``config`` (one per flag; ``skip``: dotted paths or field names left out)."""
    out: dict[str, OptionSpec] = {}
    for path, f, kind in _fields(config):
        if path in skip or f.name in skip:
            continue
        flag = flag_of(f)
        if flag in out:  # a flag shared by nested fields sets them all
            if out[flag].kind != kind:
                raise TypeError(f"{config.__name__}: {flag} is declared with types {out[flag].kind} and {kind}")
            out[flag] = dataclasses.replace(out[flag], paths=out[flag].paths + (path,))
            continue
        out[flag] = OptionSpec(flag, flag[2:].replace("-", "_"), (path,), kind, _default(f), f.metadata.get("help", ""))
    return list(out.values())


def _optional(kind: Any) -> tuple[Any, bool]:
    """``(X, True)`` for ``X | None``, else ``(kind, False)``."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(kind)) == 2:
            return args[0], True
    return kind, False


def _number(kind: type) -> Callable[[str], Any]:
    """A parser for one int or float that names the option in its refusal (NaN and inf refused)."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        return value
    parse.__name__ = kind.__name__
    return parse


def add_options(parser: argparse.ArgumentParser, config: type, *, skip: tuple[str, ...] = (),
                defaults: Mapping[str, Any] | None = None) -> list[OptionSpec]:
    """Add ``config``'s options to ``parser`` (``defaults``: another default per field name or path,
    for a subcommand whose default differs from the library's). Returns the specs added."""
    added = []
    overrides = dict(defaults or {})
    fields_by_path = {path: f for path, f, _ in _fields(config)}
    for spec in specs(config, skip):
        f = fields_by_path[spec.paths[0]]
        default = overrides.get(spec.paths[0], overrides.get(f.name, spec.default))
        spec = dataclasses.replace(spec, default=default)
        kind, optional = _optional(spec.kind)
        kw: dict[str, Any] = {"dest": spec.dest, "default": default, "metavar": f.metadata.get("metavar")}
        shown = "none" if default is None else (" ".join(map(str, default)) if isinstance(default, tuple) else default)
        text = spec.help + (f" (default {shown})" if default is not dataclasses.MISSING and kind is not bool else "")
        parse = f.metadata.get("parse")
        if kind is bool and not optional:
            kw.update(action=argparse.BooleanOptionalAction)
            text = spec.help + (" (default on)" if default else "")
        elif typing.get_origin(kind) is Literal:
            kw.update(choices=list(typing.get_args(kind)), type=parse or type(typing.get_args(kind)[0]))
        elif typing.get_origin(kind) is tuple:
            items = typing.get_args(kind)
            kw.update(nargs=len(items), type=parse or _number(items[0]))
        elif kind in (int, float):
            kw.update(type=parse or _number(kind))
        else:
            kw.update(type=parse or kind)
        if default is dataclasses.MISSING:
            kw.update(required=True)
            del kw["default"]
        if kw["metavar"] is None:
            del kw["metavar"]
        parser.add_argument(spec.flag, *f.metadata.get("aliases", ()), help=text, **kw)
        added.append(spec)
    return added


def build(config: type, args: argparse.Namespace, skip: tuple[str, ...] = (), **given: Any) -> Any:
    """``config`` from the parsed ``args`` (nested configs built too); ``given`` fields win over
    ``args`` (the values a subcommand computes itself). Validation is the config's own."""
    values: dict[str, Any] = {}
    for spec in specs(config, skip):
        if hasattr(args, spec.dest):
            value = getattr(args, spec.dest)
            for path in spec.paths:
                values[path] = tuple(value) if isinstance(value, list) else value
    return _assemble(config, values, given)


def _assemble(config: type, values: dict[str, Any], given: Mapping[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(config)
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        path = prefix + f.name
        if prefix == "" and f.name in given:
            kw[f.name] = given[f.name]
        elif f.metadata.get("nested"):
            kw[f.name] = _assemble(hints[f.name], values, {}, path + ".")
        elif path in values:
            kw[f.name] = values[path]
    return config(**kw)


def flags_by_field(*configs: type) -> dict[str, str]:
    """``{field name or dotted path: flag}`` of the configs' options, for error messages in the
    user's terms (a :class:`~narrowpass.core.errors.ConfigError` names the field)."""
    out: dict[str, str] = {}
    for config in configs:
        for path, f, _ in _fields(config):
            out.setdefault(f.name, flag_of(f))
            out[path] = flag_of(f)
    return out

