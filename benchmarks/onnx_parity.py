"""The exported policies' largest logit difference from torch (docs/results/policy-step.md).

Both shipped policies are exported to ONNX (:func:`narrowpass.rl.export.export_onnx`) and run by ONNX
Runtime on 1,000 observations recorded while each policy answers 6 swap and 6 follow held-out
queries (the setting of ``tests/test_onnx.py``, which asserts at most 1e-5); prints the largest
absolute difference of the logits from torch's and whether the chosen actions agree.

Usage: ``.venv/bin/python benchmarks/onnx_parity.py`` (needs the rl and onnx extras).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch

from narrowpass.pipelines.evaluate import held_out_problems
from narrowpass.rl.export import OnnxPolicy, export_onnx, record_inputs
from narrowpass.rl.masked_policy import load_masked_policy, masked_log_probs

DATA = Path(__file__).resolve().parents[1] / "src" / "narrowpass" / "data"


def main() -> None:
    problems = [p for pair in zip(held_out_problems("swap", 6), held_out_problems("follow", 6)) for p in pair]
    with tempfile.TemporaryDirectory() as folder:
        for name in ("policy.pt", "policy_reference.pt"):
            policy, _ = load_masked_policy(DATA / name)
            x = record_inputs(policy, problems, 1000, seed=0)
            got = OnnxPolicy(export_onnx(DATA / name, Path(folder) / f"{Path(name).stem}.onnx")).run(
                x.view, x.goal, x.mask, x.guidance)
            with torch.no_grad():
                logits, _ = policy(torch.from_numpy(x.view), torch.from_numpy(x.network_goal()))
                best = masked_log_probs(logits, torch.from_numpy(x.mask)).argmax(dim=1).numpy()
            print(f"{name:<20} {len(x.view)} observations: max |logit - torch| {np.abs(got.logits - logits.numpy()).max():.2e}, "
                  f"actions equal: {bool((got.action == best).all())}")


if __name__ == "__main__":
    main()
