"""Options generated from config dataclasses (narrowpass.core.options): one declaration per option gives
its flag, type, choices, default and help; the config built back from the command line equals the
one built in Python; nested configs flatten and a shared flag sets every field it names."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Literal

import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build, flags_by_field, nested, option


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
        if self.lr <= 0:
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


@pytest.mark.parametrize("words", [["--samples", "x"], ["--lr", "nan"], ["--lr", "inf"], ["--estimator", "other"],
                                   ["--hidden-field", "3"], ["--seeds", "1"]])
def test_bad_values_are_refused_by_the_parser(words):
    with pytest.raises((argparse.ArgumentError, SystemExit)):
        parser_for().parse_args(words)


def test_validation_is_the_configs_own():
    with pytest.raises(ConfigError, match="lr: must be positive"):
        build(Outer, parser_for().parse_args(["--lr", "-1"]))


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
