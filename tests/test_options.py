"""Options generated from config dataclasses (narrowpass.core.options): one declaration per option gives
its flag, type, choices, default and help; the config built back from the command line equals the
one built in Python; nested configs flatten and a shared flag sets every field it names."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Literal

import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.core.options import (
    add_options,
    build,
    flags_by_field,
    given_options,
    nested,
    option,
    parse_seed,
    positive_int,
    refuse_foreign_options,
)


@dataclass(frozen=True)
class Inner:
    hidden: int = option(32, "hidden units")
    seed: int = option(0, "seed of the network")


@dataclass(frozen=True)
class Outer:
    samples_per_problem: int = option(64, "samples per problem", flag="--samples")
    lr: float = option(3e-3, "learning rate")
    estimator: Literal["importance", "choice"] = option("importance", "the estimator")
    pin: bool = option(False, "pin the shaping", aliases=("--pin-shaping",))
    cache: str | None = option(None, "a cache folder", metavar="DIR")
    seeds: tuple[int, int] = option((0, 10), "first and end seed")
    hidden_field: int = option(7, "not on the command line", cli=False)
    net: Inner = nested(Inner)
    seed: int = option(0, "seed of everything")

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ConfigError("lr", f"must be positive, got {self.lr!r}")


def parser_for(config=Outer, **kw) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_options(p, config, **kw)
    return p


def test_defaults_round_trip_to_the_python_config():
    assert build(Outer, parser_for().parse_args([])) == Outer()


def test_each_type_parses_from_its_declaration():
    args = parser_for().parse_args(["--samples", "8", "--lr", "0.5", "--estimator", "choice", "--pin-shaping",
                                    "--cache", "c", "--seeds", "3", "9", "--hidden", "16", "--seed", "5"])
    got = build(Outer, args)
    assert got == Outer(samples_per_problem=8, lr=0.5, estimator="choice", pin=True, cache="c", seeds=(3, 9),
                        net=Inner(hidden=16, seed=5), seed=5)  # one --seed sets both seeds
    assert build(Outer, parser_for().parse_args(["--no-pin"])).pin is False


@pytest.mark.parametrize("words", [["--samples", "x"], ["--samples", "1.5"], ["--lr", "x"], ["--estimator", "other"],
                                   ["--hidden-field", "3"], ["--seeds", "1"]])
def test_bad_values_are_refused_by_the_parser(words):
    with pytest.raises((argparse.ArgumentError, SystemExit)):
        parser_for().parse_args(words)


def test_validation_is_the_configs_own():
    with pytest.raises(ConfigError, match="lr: must be positive"):
        build(Outer, parser_for().parse_args(["--lr", "-1"]))
    with pytest.raises(ConfigError, match="lr: must be positive, got nan"):  # a float's range is the config's rule
        build(Outer, parser_for().parse_args(["--lr", "nan"]))


def test_help_names_the_default_and_the_choices():
    text = parser_for().format_help()
    assert "samples per problem (default 64)" in text
    assert "{importance,choice}" in text and "--no-pin" in text and "DIR" in text
    assert "--hidden-field" not in text


def test_skip_defaults_and_given_values():
    p = parser_for(skip=("cache",), defaults={"lr": 0.1})
    args = p.parse_args([])
    assert not hasattr(args, "cache")
    assert build(Outer, args, skip=("cache",), cache="given") == Outer(lr=0.1, cache="given")


def test_required_when_no_default():
    @dataclass(frozen=True)
    class Needs:
        demos: str = option(help="the dataset")

    with pytest.raises((argparse.ArgumentError, SystemExit)):
        parser_for(Needs).parse_args([])
    assert build(Needs, parser_for(Needs).parse_args(["--demos", "d.h5"])) == Needs("d.h5")


def test_flags_by_field_maps_field_names_and_paths():
    flags = flags_by_field(Outer)
    assert flags["samples_per_problem"] == "--samples" and flags["net.hidden"] == "--hidden"
    assert flags["seed"] == "--seed"


@dataclass(frozen=True)
class Learner:
    steps: int = option(100, "agent steps", flag="--timesteps")
    worlds: int = option(32, "worlds", parse=positive_int)
    valid_only: bool = option(True, "sample every action", flag="--all-actions", invert=True)
    seed: int = option(0, "seed", parse=parse_seed)


@dataclass(frozen=True)
class Cloner:
    datasets: tuple[str, ...] = option((), "datasets", metavar="D")
    worlds: int = option(16, "worlds", parse=positive_int)
    planner: str = option("b", "planner", choices=lambda: {"b": 1, "a": 2})
    seed: int = option(0, "seed", parse=parse_seed)


def union_parser(**kw) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_options(p, Learner, Cloner, **kw)
    return p


def test_configs_share_a_parser_and_each_keeps_its_own_default():
    p = union_parser(defaults={"steps": 500})
    args = p.parse_args([])
    assert given_options(args) == frozenset()
    assert build(Learner, args) == Learner(steps=500) and build(Cloner, args) == Cloner()  # worlds 32 and 16
    args = p.parse_args(["--worlds", "4", "--seed", "7", "--datasets", "x", "y", "--all-actions", "--planner", "a"])
    assert given_options(args) == {"worlds", "seed", "datasets", "all_actions", "planner"}  # destinations
    assert build(Learner, args) == Learner(steps=500, worlds=4, valid_only=False, seed=7)
    assert build(Cloner, args) == Cloner(datasets=("x", "y"), worlds=4, planner="a", seed=7)
    assert "--no-all-actions" not in p.format_help() and "{a,b}" in p.format_help()


@pytest.mark.parametrize("words", [["--worlds", "0"], ["--seed", "-1"], ["--seed", str(2**63)], ["--planner", "c"],
                                   ["--datasets"]])
def test_parse_time_rules(words):
    with pytest.raises((argparse.ArgumentError, SystemExit)):
        union_parser().parse_args(words)


def test_keep_adds_only_the_named_fields():
    p = argparse.ArgumentParser()
    add_options(p, Outer, Learner, keep={Learner: ("worlds",)})
    flags = {o for a in p._actions for o in a.option_strings}
    assert "--worlds" in flags and "--timesteps" not in flags and "--samples" in flags


def test_an_option_of_an_unchosen_config_is_refused_by_name():
    choices = {"ppo": (Learner,), "bc": (Cloner,)}
    p = union_parser()
    refuse_foreign_options(p.parse_args(["--worlds", "3", "--seed", "1"]), "--algo", "bc", choices)  # both have them
    with pytest.raises(ConfigError, match=r"^algo: --timesteps is an option of --algo ppo, not of --algo bc$"):
        refuse_foreign_options(p.parse_args(["--timesteps", "100"]), "--algo", "bc", choices)  # even at its default
    refuse_foreign_options(p.parse_args(["--timesteps", "9"]), "--algo", "bc", choices, also={"bc": ("--timesteps",)})
    with pytest.raises(ConfigError, match="--datasets is an option of --algo bc, not of --algo ppo"):
        refuse_foreign_options(p.parse_args(["--datasets", "d"]), "--algo", "ppo", choices)
