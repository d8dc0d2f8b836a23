"""Command-line options declared once, on the config dataclasses they set.

A config field that a user may set from the command line is declared with :func:`option`: its
default, its one-line help and, where the flag is not the field's name, its flag. The command line
(:mod:`narrowpass.cli`) generates each subcommand's options from its configs with
:func:`add_options` and builds each config back from the parsed arguments with :func:`build`, so
the option's name, type, choices, default and doc live in one place, and the config's own
validation (``__post_init__``) is the only home of its rules, for the Python API and the command
line alike. A :class:`~narrowpass.core.errors.ConfigError` names the field; :func:`flags_by_field`
gives the flag the user typed for it.

Types come from the annotations: ``int``, ``float``, ``str``, ``bool`` (``--x`` / ``--no-x``),
``Literal[...]`` (choices), ``X | None`` (default ``None``), ``tuple[int, int]`` (two values),
``tuple[str, ...]`` (one or more). A field whose type is itself a config dataclass is nested: its
options are added beside the parent's (flattened), and a flag that several fields share
(``--seed``) sets all of them, within one config or across the configs given to one parser.

The parsed namespace remembers which options were given on the command line
(:func:`given_options`): :func:`build` takes a value only from those (the others keep the
config's default, or the subcommand's own default given to :func:`add_options`), and a command that
chooses among configs (``train --algo``) refuses an option of a config it did not choose
(:func:`refuse_foreign_options`).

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
import types
import typing
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, Literal

from narrowpass.core.errors import ConfigError, check_seed

GIVEN = "_options_given"
"""The namespace attribute holding the destinations of the options given on the command line."""
DEFAULTS = "_options_defaults"
"""The parser default holding a subcommand's own defaults (``add_options(defaults=...)``), by field path."""


def option(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | None = None,  # noqa: A002
           aliases: tuple[str, ...] = (), metavar: str | tuple[str, ...] | None = None,
           parse: Callable[[str], Any] | None = None, choices: Iterable[Any] | Callable[[], Iterable[Any]] | None = None,
           invert: bool = False, default_factory: Any = dataclasses.MISSING, cli: bool = True) -> Any:
    """A dataclass field that is also a command-line option (see the module docstring).

    ``flag`` replaces the default ``--field-name``; ``aliases`` are further flags; ``parse`` turns
    the typed text into the value (instead of the annotation's type); ``choices`` (or a function
    returning them, for a registry that grows) restricts the values; ``invert``: a bool field that
    the flag (which takes no value) switches off (``--all-actions`` sets ``valid_actions_only=False``); ``cli=False``
    documents a field that the command line does not offer."""
    metadata = {"help": help, "flag": flag, "aliases": tuple(aliases), "metavar": metavar, "parse": parse,
                "choices": choices, "invert": invert, "cli": cli}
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
    """The flag of option field ``f``: its own, or ``--field-name``."""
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
    """A parser for one int or float that names the option in its refusal (a float's range, NaN and
    inf included, is the config's to check: its own words, for the Python API too)."""
    def parse(text: str) -> Any:
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    parse.__name__ = kind.__name__
    return parse


def int_at_least(low: int, words: str) -> Callable[[str], int]:
    """A ``parse`` for :func:`option`: an integer ``>= low``, refused while parsing as "must be a
    <words> integer, got '0'" (a count whose refusal needs no config to say it)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"must be a {words} integer, got {text!r}")
        return value

    parse.__name__ = "int"
    return parse


positive_int = int_at_least(1, "positive")
non_negative_int = int_at_least(0, "non-negative")  # counts where 0 means none


def parse_seed(text: str) -> int:
    """A ``parse`` for seed options: :func:`~narrowpass.core.errors.check_seed`'s rule, while parsing."""
    try:
        value = int(text)
        check_seed("seed", value)
    except (ValueError, ConfigError):
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63), got {text!r}") from None
    return value


parse_seed.__name__ = "int"


def _mark_given(namespace: argparse.Namespace, dest: str) -> None:
    setattr(namespace, GIVEN, getattr(namespace, GIVEN, frozenset()) | {dest})


class _Store(argparse.Action):
    """argparse's ``store``, remembering that the option was given."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, values)
        _mark_given(namespace, self.dest)


class _Switch(argparse.BooleanOptionalAction):
    """``--x`` / ``--no-x``, remembering that the option was given."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        super().__call__(parser, namespace, values, option_string)
        _mark_given(namespace, self.dest)


class _Flag(argparse.Action):
    """A flag that takes no value (an inverted field's switch), remembering that it was given."""

    def __init__(self, option_strings: Sequence[str], dest: str, default: Any = False, required: bool = False,
                 help: str | None = None) -> None:  # noqa: A002
        super().__init__(option_strings, dest, nargs=0, default=default, required=required, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, True)
        _mark_given(namespace, self.dest)


def given_options(args: argparse.Namespace) -> frozenset[str]:
    """The destinations of the generated options that ``args``' command line gave."""
    return frozenset(getattr(args, GIVEN, frozenset()))


def _shown(value: Any) -> str:
    if value is None or value == "" or value == ():
        return "none"
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def add_options(parser: argparse.ArgumentParser, *configs: type, skip: tuple[str, ...] = (),
                keep: Mapping[type, Sequence[str]] | None = None,
                defaults: Mapping[str, Any] | None = None) -> list[OptionSpec]:
    """Add the options of ``configs`` to ``parser``, each flag once (a flag that several configs
    declare, with one type, sets each of them). ``skip``: dotted paths or field names left out;
    ``keep``: of the configs it names, only these paths. ``defaults``: the subcommand's own default
    per field path or name, where it differs from the library's (shown in the help, and used by
    :func:`build` when the option is not given). Returns the specs added."""
    overrides = dict(defaults or {})
    merged: dict[str, tuple[OptionSpec, dataclasses.Field]] = {}
    for config in configs:
        fields_by_path = {path: f for path, f, _ in _fields(config)}
        kept = (keep or {}).get(config)
        for spec in specs(config, skip):
            if kept is not None and not set(spec.paths) & set(kept):
                continue
            if spec.flag in merged:
                first = merged[spec.flag][0]
                if first.kind != spec.kind:
                    raise TypeError(f"{spec.flag} is declared with types {first.kind} and {spec.kind}")
                merged[spec.flag] = (dataclasses.replace(first, paths=first.paths + spec.paths), merged[spec.flag][1])
            else:
                merged[spec.flag] = (spec, fields_by_path[spec.paths[0]])
    added = []
    for spec, f in merged.values():
        default = overrides.get(spec.paths[0], overrides.get(f.name, spec.default))
        spec = dataclasses.replace(spec, default=default)
        kind, optional = _optional(spec.kind)
        kw: dict[str, Any] = {"dest": spec.dest, "default": default, "metavar": f.metadata.get("metavar"),
                              "action": _Store}
        text = spec.help + (f" (default {_shown(default)})" if default is not dataclasses.MISSING and kind is not bool
                            else "")
        parse, choices = f.metadata.get("parse"), f.metadata.get("choices")
        if kind is bool and not optional:
            if f.metadata.get("invert", False):  # the flag switches the field off
                kw.update(action=_Flag, default=not default)
                text = spec.help
            else:
                kw.update(action=_Switch)
                text = spec.help + (" (default on)" if default else "")
        elif typing.get_origin(kind) is Literal:
            kw.update(choices=list(typing.get_args(kind)), type=parse or type(typing.get_args(kind)[0]))
        elif typing.get_origin(kind) is tuple:
            items = typing.get_args(kind)
            variable = len(items) == 2 and items[1] is Ellipsis
            item = items[0]
            kw.update(nargs="+" if variable else len(items),
                      type=parse or (_number(item) if item in (int, float) else item))
        elif kind in (int, float):
            kw.update(type=parse or _number(kind))
        else:
            kw.update(type=parse or kind)
        if choices is not None:
            kw.update(choices=sorted(choices()) if callable(choices) else list(choices))
        if default is dataclasses.MISSING:
            kw.update(required=True)
            del kw["default"]
        if kw["metavar"] is None:
            del kw["metavar"]
        parser.add_argument(spec.flag, *f.metadata.get("aliases", ()), help=text, **kw)
        added.append(spec)
    if overrides:
        parser.set_defaults(**{DEFAULTS: {**(parser.get_default(DEFAULTS) or {}), **overrides}})
    return added


def build(config: type, args: argparse.Namespace, skip: tuple[str, ...] = (), **given: Any) -> Any:
    """``config`` from the parsed ``args`` (nested configs built too): each option given on the
    command line sets its fields, the others keep the subcommand's default (``add_options(defaults=)``)
    or the config's own; ``given`` fields win over both (the values a subcommand computes itself).
    Validation is the config's own."""
    typed = given_options(args)
    overrides = getattr(args, DEFAULTS, None) or {}
    fields_by_path = {path: f for path, f, _ in _fields(config)}
    values: dict[str, Any] = {}
    for spec in specs(config, skip):
        for path in spec.paths:
            name = fields_by_path[path].name
            if spec.dest in typed:
                value = getattr(args, spec.dest)
                if fields_by_path[path].metadata.get("invert"):
                    value = not value
            elif path in overrides or name in overrides:
                value = overrides.get(path, overrides.get(name))
            else:
                continue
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


def refuse_foreign_options(args: argparse.Namespace, choice: str, chosen: str,
                           configs: Mapping[str, Sequence[type]], also: Mapping[str, Sequence[str]] | None = None) -> None:
    """Refuse, naming it, an option given on the command line that none of the chosen configs
    ``configs[chosen]`` has but another choice's do: ``"--x is an option of --algo ppo, not of
    --algo bc"``, a :class:`~narrowpass.core.errors.ConfigError` of the ``choice`` option.
    ``also``: flags a choice takes beyond its configs' (a subcommand's own conversions)."""
    def flags(name: str) -> set[str]:
        return {spec.flag for config in configs[name] for spec in specs(config)} | set((also or {}).get(name, ()))

    dest_flags = {spec.dest: spec.flag for name in configs for config in configs[name] for spec in specs(config)}
    mine = flags(chosen)
    for dest in sorted(given_options(args)):
        flag = dest_flags.get(dest)
        if flag is None or flag in mine:
            continue
        owners = [name for name in configs if flag in flags(name)]
        raise ConfigError(choice.lstrip("-").replace("-", "_"),
                          f"{flag} is an option of {choice} {' and '.join(owners)}, not of {choice} {chosen}")
