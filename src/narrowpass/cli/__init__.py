"""The ``narrowpass`` command line. Run ``narrowpass --help`` or ``narrowpass COMMAND --help``.

One module per subcommand (:mod:`narrowpass.cli.common` says what each holds); :data:`COMMANDS`
lists them, and :func:`main` imports only the chosen one, so that ``narrowpass plan`` loads no
learner and ``narrowpass --help`` none at all."""

from __future__ import annotations

import argparse
import importlib

from narrowpass.cli.common import Command, command_parser, run_command

COMMANDS = {
    "plan": Command("narrowpass.cli.plan", "plan both robots' paths with a planner, print status/cost/times, draw them"),
    "demos": Command("narrowpass.cli.demos", "generate expert demonstrations (parallel, resumable) into an HDF5 dataset"),
    "irl": Command("narrowpass.cli.irl", "learn a reward from demonstrations with MaxEnt deep IRL (needs the irl extra)",
                   "irl"),
    "train": Command("narrowpass.cli.train", "train the shared per-robot policy: behaviour cloning or PPO (needs the rl "
                                             "extra)", "rl"),
    "labels": Command("narrowpass.cli.labels", "label the policy's own stalls with the local fallback's way out, for "
                                               "train --imitation (needs the rl extra)", "rl"),
    "rl-irl": Command("narrowpass.cli.rl_irl", "the RL-IRL loop: the expert chooses among the policy's rollouts, the "
                                               "reward is refitted, PPO on the learned reward (needs the rl extra)", "rl"),
    "evaluate": Command("narrowpass.cli.evaluate", "planners and policies on the same seeded queries: success, length, "
                                                   "time"),
    "irl-eval": Command("narrowpass.cli.irl_eval", "validation table of learned rewards against the expert's known cost "
                                                   "(needs the irl extra)", "irl"),
    "episode": Command("narrowpass.cli.episode", "run one episode of a simple policy on any map and save PNG + GIF"),
    "map": Command("narrowpass.cli.map", "load a map, print its size, occupancy and fingerprint, optionally plot it"),
    "export": Command("narrowpass.cli.export", "write a policy as ONNX for a robot stack, checked against torch (needs "
                                               "the rl and onnx extras)", "rl"),
}
"""Every subcommand: its module, its one-line help, and the extra it always needs."""


def main(argv: list[str] | None = None) -> int:
    """Run the command in ``argv`` (default: the process's arguments); see :func:`~narrowpass.cli.common.run_command`."""
    return run_command(COMMANDS, argv)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (imports them all: for the tests and the docs' command checker)."""
    return command_parser(COMMANDS, {name: importlib.import_module(c.module) for name, c in COMMANDS.items()})[0]
