"""``narrowpass export``: a masked policy (by default the shipped one) as a file a robot stack
loads: ONNX, checked against torch before it is written (:func:`narrowpass.rl.export.export_onnx`;
its inputs and outputs are docs/policy-contract.md)."""

from __future__ import annotations

import argparse

from narrowpass.core.options import parse_seed, positive_int
from narrowpass.pipelines.policy_planner import DEFAULT_POLICY
from narrowpass.rl.export import export_onnx, input_names
from narrowpass.rl.masked_policy import load_masked_policy

DESCRIPTION = ("Write the policy network of a masked-policy checkpoint as an ONNX graph (inputs: the robot's view, "
               "goal, guidance and valid-action mask; outputs: logits, masked log-probabilities and the most probable "
               "valid action; docs/policy-contract.md). ONNX Runtime is checked against torch on observations recorded "
               "in the simulator before the file is written. Needs the rl and onnx extras.")
CONFIGS = ()
OUTPUTS = {"onnx": (".onnx",)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--onnx", required=True, metavar="OUT.onnx", help="write the ONNX graph here")
    p.add_argument("--policy", default=None, help=f"masked-policy checkpoint (default: the shipped one, {DEFAULT_POLICY.name})")
    p.add_argument("--check-observations", type=positive_int, default=256,
                   help="recorded observations on which ONNX Runtime must match torch before writing (default 256)")
    p.add_argument("--seed", type=parse_seed, default=0, help="seed of the queries the observations are recorded on "
                                                               "(default 0)")


def extras(args: argparse.Namespace) -> list:
    return [("narrowpass export --onnx", "onnx", ("onnx", "onnxruntime"))]


def run(args: argparse.Namespace) -> int:
    path = export_onnx(args.policy or DEFAULT_POLICY, args.onnx, check_observations=args.check_observations,
                       seed=args.seed)
    names = input_names(load_masked_policy(args.policy or DEFAULT_POLICY)[0].config)
    print(f"policy       {args.policy or DEFAULT_POLICY}")
    print(f"onnx         {path} ({path.stat().st_size / 1024:.1f} KiB; inputs {', '.join(names)}; "
          f"checked against torch on {args.check_observations} recorded observations)")
    return 0
