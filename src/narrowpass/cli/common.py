"""What the subcommands of ``narrowpass`` share: the parser that refuses in one line, the map
options, the output checks, the wording of errors in the user's terms, the optional extras, the
policy planner's options, and :func:`run_command` (``narrowpass.cli.main``).

A subcommand is a module of this package with ``DESCRIPTION``, ``CONFIGS`` (the configs whose
options it generates, :mod:`narrowpass.core.options`), ``OUTPUTS`` (``{dest: FOLDER, a suffix
tuple, or None for any file}``, or a function of the parsed arguments that returns it; checked
writable before the work), ``add_arguments(parser)`` and
``run(args) -> int``; optionally ``extras(args)`` (the optional dependencies this command line
needs) and ``RESUME`` or ``resume_hint(args)`` (what to tell a user who pressed Ctrl-C).
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
import warnings
from collections.abc import Mapping
from types import ModuleType
from typing import Any, NamedTuple, NoReturn

from narrowpass.core.errors import (
    ConfigError,
    Interrupted,
    MissingDependencyError,
    NarrowpassError,
    WorkerError,
    require,
)
from narrowpass.core.fileio import check_output_path
from narrowpass.core.options import flags_by_field
from narrowpass.world.problems import MAP_HELP

FOLDER = "folder"
"""An output that names a folder (in ``OUTPUTS``; a suffix tuple names a file with one of those
endings, ``None`` any file): checked by :func:`run_command` before the work."""

SCENARIO_HELP = ("start/goal scenario: swap or follow (on maps other than narrow_passage: robots crossing a single-lane "
                 "place in opposite or the same direction) or random")

OPTIONAL_MODULES = {"torch": "rl", "stable_baselines3": "sb3", "ompl": "ompl", "ray": "ray", "minari": "minari",
                    "onnx": "onnx", "onnxruntime": "onnx"}
"""The extra that installs each optional dependency (torch: ``rl``, or ``irl`` for the IRL commands)."""

Extra = tuple[str, str, tuple[str, ...]]
"""``(what needs it, the extra, its modules)``: an optional dependency of a command line."""


class Command(NamedTuple):
    """A subcommand: its module, its one-line help, and the extra it always needs (``None``: none)."""

    module: str
    help: str
    extra: str | None = None


class Parser(argparse.ArgumentParser):
    """argparse, with each refusal on one line that points to ``--help`` instead of printing the usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def add_map_options(parser: argparse.ArgumentParser, positional: bool = False) -> None:
    """The map (``--map``, or a positional ``map``) and the two scales a map file may need."""
    if positional:
        parser.add_argument("map", help=MAP_HELP)
    else:
        parser.add_argument("--map", default="narrow_passage", help=MAP_HELP + " (default: narrow_passage)")
    add_map_scales(parser)


def add_map_scales(parser: argparse.ArgumentParser) -> None:
    """The two scales a map file may need (where a config declares the map itself: ``narrowpass demos``)."""
    parser.add_argument("--cell-size", type=float, default=None, help="metres per cell for MovingAI .map files")
    parser.add_argument("--resolution", type=float, default=None, help="metres per pixel for image and .npy maps")


def map_kwargs(args: argparse.Namespace) -> dict:
    """The map options given, as :func:`narrowpass.world.problems.resolve_map` takes them."""
    return {name: getattr(args, name) for name in ("cell_size", "resolution") if getattr(args, name) is not None}


def is_reference_map(name: str) -> bool:
    return name.removeprefix("builtin:") == "narrow_passage"


def check_outputs(args: argparse.Namespace, outputs: Mapping[str, Any]) -> None:
    """Refuse, before any work, an output option that cannot be written
    (:func:`~narrowpass.core.fileio.check_output_path`)."""
    for dest, kind in outputs.items():
        value = getattr(args, dest, None)
        if value:
            check_output_path(dest, value, suffixes=None if kind == FOLDER else kind, folder=kind == FOLDER)


def option_flags(module: ModuleType, parser: argparse.ArgumentParser) -> dict[str, str]:
    """``{field or dest: flag}`` of a subcommand: its configs' fields (paths and names), then its
    own options by destination."""
    flags = flags_by_field(*module.CONFIGS)
    for action in parser._actions:
        long = [o for o in action.option_strings if o.startswith("--")]
        if long:
            flags.setdefault(action.dest, long[0])
    return flags


def in_option_terms(exc: ConfigError, flags: Mapping[str, str]) -> str:
    """``exc``'s message with the field it names written as the user typed it (exact lookup:
    ``demo_resets: ...`` -> ``--demo-resets: ...``); a field that is no option stays as it is."""
    message, head = str(exc), f"{exc.field}: "
    flag = flags.get(exc.field)
    return f"{flag}: {message[len(head):]}" if flag and message.startswith(head) else message


def command_parser(commands: Mapping[str, Command], modules: Mapping[str, ModuleType]) -> tuple[Parser, dict]:
    """The ``narrowpass`` parser, every command of ``commands`` listed, the options of those in
    ``modules`` added; returns it and the subparsers by command."""
    parser = Parser(prog="narrowpass",
                    description="Two square robots pass a narrow corridor that fits only one of them: simulator, maps "
                                "and tools.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers = {}
    for name, entry in commands.items():
        module = modules.get(name)
        subparsers[name] = sub.add_parser(name, help=entry.help, description=module.DESCRIPTION if module else None)
        if module is not None:
            module.add_arguments(subparsers[name])
    return parser, subparsers


def _resume_hint(module: ModuleType, args: argparse.Namespace) -> str:
    hint = module.resume_hint(args) if hasattr(module, "resume_hint") else getattr(module, "RESUME", None)
    return f"; {hint}: {args.command_line}" if hint else ""


def run_command(commands: Mapping[str, Command], argv: list[str] | None = None) -> int:
    """Run the command in ``argv`` (default: the process's arguments), importing only its module;
    every bad input ends in one line on stderr and exit status 1 (2 for what argparse refuses),
    Ctrl-C in exit status 130."""
    words = sys.argv[1:] if argv is None else list(argv)
    chosen = words[0] if words and words[0] in commands else None
    name = f"narrowpass {chosen}" if chosen else "narrowpass"

    def one_line(message: Warning | str, *_args: Any, **_kwargs: Any) -> None:
        print(f"{name}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = one_line
        module = None
        if chosen is not None:
            try:
                if commands[chosen].extra:  # before its module, which imports what the extra installs
                    require(name, commands[chosen].extra, "torch")
                module = importlib.import_module(commands[chosen].module)
            except MissingDependencyError as exc:
                print(f"{name}: error: {exc}", file=sys.stderr)
                return 1
        parser, subparsers = command_parser(commands, {chosen: module} if module else {})
        args = parser.parse_args(words)
        if module is None:
            parser.print_help()
            return 2
        args.command_line = "narrowpass " + shlex.join(words)
        try:
            for what, extra, needed in getattr(module, "extras", lambda _: [])(args):
                require(what, extra, *needed)
            check_outputs(args, module.OUTPUTS(args) if callable(module.OUTPUTS) else module.OUTPUTS)
            return int(module.run(args))
        except ConfigError as exc:
            print(f"{name}: error: {in_option_terms(exc, option_flags(module, subparsers[chosen]))}", file=sys.stderr)
            return 1
        except WorkerError as exc:  # what the workers finished is kept: say how to go on
            print(f"{name}: error: {exc}{_resume_hint(module, args)}", file=sys.stderr)
            return 1
        except (NarrowpassError, FileNotFoundError) as exc:
            print(f"{name}: error: {exc}", file=sys.stderr)
            return 1
        except ModuleNotFoundError as exc:  # an optional dependency that no up-front check asked for
            missing = (exc.name or "").partition(".")[0]
            if missing not in OPTIONAL_MODULES:
                raise
            extra = commands[chosen].extra if missing == "torch" and commands[chosen].extra else OPTIONAL_MODULES[missing]
            print(f"{name}: error: {MissingDependencyError('this command', missing, extra)}", file=sys.stderr)
            return 1
        except KeyboardInterrupt as exc:
            kept = f": {exc}" if isinstance(exc, Interrupted) and str(exc) else ""
            print(f"{name}: interrupted{kept}{_resume_hint(module, args)}", file=sys.stderr)
            return 130
