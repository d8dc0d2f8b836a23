"""The shipped policies exported to ONNX (narrowpass.rl.export): parity with the torch model on
observations recorded in the simulator, the runner's refusals, and docs/policy-contract.md
checked against the code and the exported files."""

from __future__ import annotations

import hashlib
import inspect
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

import onnx  # noqa: E402

from narrowpass.core.errors import ConfigError, MissingDependencyError  # noqa: E402
from narrowpass.pipelines.evaluate import held_out_problems  # noqa: E402
from narrowpass.rl import export  # noqa: E402
from narrowpass.rl.export import (  # noqa: E402
    OUTPUTS,
    VIEW_CHANNELS,
    OnnxExportError,
    OnnxPolicy,
    export_onnx,
    input_names,
    policy_contract,
    record_inputs,
)
from narrowpass.rl.masked_policy import PolicyCheckpointError, load_masked_policy, masked_log_probs  # noqa: E402
from narrowpass.world.actions import ActionSet  # noqa: E402
from narrowpass.world.geodesic import GeodesicDistance  # noqa: E402
from narrowpass.world.sim import FINE_VIEW_PIXELS, SimConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "src" / "narrowpass" / "data"
SHIPPED = ("policy.pt", "policy_reference.pt")
PAGE = ROOT / "docs" / "policy-contract.md"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``{checkpoint name: its ONNX file}`` for both shipped policies."""
    folder = tmp_path_factory.mktemp("onnx")
    return {name: export_onnx(DATA / name, folder / f"{Path(name).stem}.onnx") for name in SHIPPED}


def held_out_inputs(policy, count=1000):
    """``count`` robot observations of ``policy`` solving held-out swap and follow queries."""
    problems = [p for pair in zip(held_out_problems("swap", 6), held_out_problems("follow", 6), strict=True) for p in pair]
    return record_inputs(policy, problems, count, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_onnx_runtime_gives_torchs_logits_and_actions_on_1000_recorded_observations(exported, name):
    policy, _ = load_masked_policy(DATA / name)
    inputs = held_out_inputs(policy)
    assert len(inputs.view) == 1000 and inputs.view.dtype == np.uint8 and inputs.mask.dtype == np.bool_
    assert (inputs.guidance is not None) == policy.config.guidance
    # real observations, not a constant: walls, the other robot, refused moves and parked robots among them
    assert (inputs.view[:, 0] > 0).mean() > 0.05 and (inputs.view[:, 1] > 0).any()
    assert (~inputs.mask.all(axis=1)).mean() > 0.2 and (inputs.mask.sum(axis=1) == 1).any()
    got = OnnxPolicy(exported[name]).run(inputs.view, inputs.goal, inputs.mask, inputs.guidance)
    with torch.no_grad():
        logits, _ = policy(torch.from_numpy(inputs.view), torch.from_numpy(inputs.network_goal()))
        log_probs = masked_log_probs(logits, torch.from_numpy(inputs.mask)).numpy()
    assert np.abs(got.logits - logits.numpy()).max() <= 1e-5
    np.testing.assert_array_equal(got.action, log_probs.argmax(axis=1))
    np.testing.assert_array_equal(np.isfinite(got.log_probs), inputs.mask)
    np.testing.assert_allclose(got.log_probs[inputs.mask], log_probs[inputs.mask], atol=2e-5, rtol=0)


@pytest.mark.slow
def test_the_batch_axis_is_dynamic_and_rows_are_independent(exported):
    policy, _ = load_masked_policy(DATA / "policy.pt")
    inputs = held_out_inputs(policy, 40)
    runner = OnnxPolicy(exported["policy.pt"])
    whole = runner.run(inputs.view, inputs.goal, inputs.mask, inputs.guidance)
    for rows in (slice(0, 1), slice(3, 10)):
        part = runner.run(inputs.view[rows], inputs.goal[rows], inputs.mask[rows], inputs.guidance[rows])
        np.testing.assert_allclose(part.logits, whole.logits[rows], atol=1e-6, rtol=0)
        np.testing.assert_array_equal(part.action, whole.action[rows])


@pytest.mark.slow
def test_the_file_carries_the_policy_its_contract_and_its_checkpoint(exported):
    for name, path in exported.items():
        policy, _ = load_masked_policy(DATA / name)
        runner = OnnxPolicy(path)
        assert runner.config == policy.config
        assert runner.contract == policy_contract(policy.config)
        assert runner.meta["narrowpass.checkpoint"] == name
        assert runner.meta["narrowpass.checkpoint_sha256"] == hashlib.sha256((DATA / name).read_bytes()).hexdigest()
        np.testing.assert_array_equal(runner.velocities, ActionSet(5).velocities * SimConfig().vmax)
        model = onnx.load(path)
        assert model.ir_version == 8 and [(o.domain, o.version) for o in model.opset_import] == [("", export.OPSET)]
        graph = model.graph
        assert [v.name for v in graph.input] == list(input_names(policy.config))
        assert [v.name for v in graph.output] == list(OUTPUTS)


@pytest.mark.slow
def test_act_samples_the_masked_categorical_with_its_generator(exported):
    policy, _ = load_masked_policy(DATA / "policy.pt")
    inputs = held_out_inputs(policy, 20)
    runner = OnnxPolicy(exported["policy.pt"])
    one = slice(5, 6)
    args = (inputs.view[one], inputs.goal[one], inputs.mask[one], inputs.guidance[one])
    assert runner.act(*args)[0] == runner.run(*args).action[0]
    batch = [np.repeat(a, 4000, axis=0) for a in args]
    draws = runner.act(*batch, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(draws, runner.act(*batch, rng=np.random.default_rng(1)))
    assert inputs.mask[5][draws].all()
    probs = np.exp(runner.run(*args).log_probs[0].astype(np.float64))
    frequencies = np.bincount(draws, minlength=25) / len(draws)
    assert np.abs(frequencies - probs).max() < 0.03  # 4000 draws: a cell's standard deviation is at most 0.008


@pytest.mark.slow
def test_the_export_refuses_a_graph_that_differs_from_torch(tmp_path, monkeypatch):
    outputs = export._ActorGraph.outputs

    def shifted(self, view, goal, mask):
        logits, log_probs, action = outputs(self, view, goal, mask)
        return logits + 1e-3, log_probs, action

    monkeypatch.setattr(export._ActorGraph, "outputs", shifted)
    with pytest.raises(OnnxExportError, match=r"policy_reference.pt: .*largest logit difference 1\.00e-03"):
        export_onnx(DATA / "policy_reference.pt", tmp_path / "p.onnx", check_observations=32)
    assert list(tmp_path.iterdir()) == []


def _one_line(excinfo, path):
    text = str(excinfo.value)
    assert "\n" not in text and str(path) in text, text


def test_the_export_refuses_bad_paths_before_any_work(tmp_path):
    with pytest.raises(ConfigError, match="out: .*x.pt: extension '.pt' is not supported; use one of .onnx"):
        export_onnx(DATA / "policy.pt", tmp_path / "x.pt")
    kept = tmp_path / "p.onnx"
    kept.write_bytes(b"old")
    with pytest.raises(PolicyCheckpointError) as excinfo:
        export_onnx(tmp_path / "missing.pt", kept)
    _one_line(excinfo, tmp_path / "missing.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    with pytest.raises(PolicyCheckpointError) as excinfo:
        export_onnx(tmp_path / "text.pt", kept)
    _one_line(excinfo, tmp_path / "text.pt")
    assert kept.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["p.onnx", "text.pt"]


def test_loading_names_the_missing_extra(tmp_path, monkeypatch):
    path = tmp_path / "p.onnx"
    path.write_bytes(b"x")
    monkeypatch.setitem(__import__("sys").modules, "onnxruntime", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'narrowpass\[onnx\]'"):
        OnnxPolicy(path)


def test_loading_refuses_files_that_are_not_an_onnx_policy_in_one_line(tmp_path):
    foreign = onnx.helper.make_model(onnx.helper.make_graph(
        [onnx.helper.make_node("Identity", ["x"], ["y"])], "g",
        [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])]))
    onnx.save(foreign, tmp_path / "foreign.onnx")
    (tmp_path / "text.onnx").write_text("hello\n")
    (tmp_path / "folder.onnx").mkdir()
    cases = {"missing.onnx": "file does not exist", "folder.onnx": "is a folder",
             "text.onnx": "not a", "foreign.onnx": "not a narrowpass policy exported to ONNX"}
    for name, words in cases.items():
        with pytest.raises(PolicyCheckpointError, match=words) as excinfo:
            OnnxPolicy(tmp_path / name)
        _one_line(excinfo, tmp_path / name)
    with pytest.raises(PolicyCheckpointError, match="not a") as excinfo:  # a torch checkpoint
        OnnxPolicy(DATA / "policy.pt")
    _one_line(excinfo, DATA / "policy.pt")


@pytest.mark.slow
def test_loading_refuses_a_damaged_or_altered_export_in_one_line(exported, tmp_path):
    data = exported["policy.pt"].read_bytes()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 3])
    altered = {}
    for what, key, value in (("pixels", "narrowpass.policy_config", '"view_pixels": 50'),
                             ("version", "narrowpass.version", "7")):
        model = onnx.load_model_from_string(data)
        for p in model.metadata_props:
            if p.key == key:
                p.value = re.sub(r'"view_pixels": 25', value, p.value) if what == "pixels" else value
        altered[what] = tmp_path / f"{what}.onnx"
        onnx.save(model, altered[what])
    for path, words in ((tmp_path / "cut.onnx", "not"), (altered["pixels"], "graph's inputs .* are not those of"),
                        (altered["version"], "version '7'")):
        with pytest.raises(PolicyCheckpointError, match=words) as excinfo:
            OnnxPolicy(path)
        _one_line(excinfo, path)


@pytest.mark.slow
def test_run_refuses_inputs_that_break_the_contract(exported):
    guided, plain = OnnxPolicy(exported["policy.pt"]), OnnxPolicy(exported["policy_reference.pt"])
    view, goal, mask, guidance = (np.zeros((2, 4, 25, 25), np.uint8), np.zeros((2, 3), np.float32),
                                  np.ones((2, 25), bool), np.zeros((2, 2), np.float32))
    with pytest.raises(ConfigError, match=r"view: must be uint8 \(B, 4, 25, 25\), got float64"):
        guided.run(view.astype(np.float64), goal, mask, guidance)
    with pytest.raises(ConfigError, match=r"mask: must be bool \(2, 25\), got int64"):
        guided.run(view, goal, mask.astype(np.int64), guidance)
    with pytest.raises(ConfigError, match=r"goal: must be float32 \(2, 3\), got float32 \(1, 3\)"):
        guided.run(view, goal[:1], mask, guidance)
    with pytest.raises(ConfigError, match="guidance: this policy takes"):
        guided.run(view, goal, mask)
    with pytest.raises(ConfigError, match="guidance: this policy was trained without"):
        plain.run(view, goal, mask, guidance)
    assert plain.run(view, goal.astype(np.float64), mask).action.shape == (2,)


# --- docs/policy-contract.md against the code and the files ---------------------------------------

def _section(title: str) -> str:
    text = PAGE.read_text(encoding="utf-8")
    return re.split(r"\n## ", text.split(f"\n## {title}\n", 1)[1], maxsplit=1)[0]


def _rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("|---")]


def test_the_pages_figures_are_the_codes():
    figures = {row[0].strip("`"): row[2] for row in _rows(_section("The world the policy was trained in"))[1:]}
    for name in SHIPPED:
        contract = policy_contract(load_masked_policy(DATA / name)[0].config)
        for key, value in figures.items():
            assert float(value.split()[0]) == pytest.approx(contract[key], rel=1e-12), key
        assert contract["mask_rule"] == {"policy.pt": "convention", "policy_reference.pt": "any"}[name]
    page = " ".join(PAGE.read_text(encoding="utf-8").split())
    assert "mask rule of `policy.pt` is `convention`, of `policy_reference.pt` `any`" in page
    assert set(figures) >= {"dt_s", "vmax_m_per_s", "robot_size_m", "view_size_m", "view_pixels", "metres_per_pixel",
                            "goal_distance_scale_m", "stop_action"}
    lookahead = inspect.signature(GeodesicDistance.guide).parameters["lookahead"].default
    assert f"lookahead {lookahead:.1f} m" in _section("Inputs")


def test_the_pages_action_table_is_the_action_set():
    rows = [r for r in _rows(_section("Actions")) if r[0].isdigit()]
    table = np.array([[float(r[1]), float(r[2])] for r in rows])
    assert [int(r[0]) for r in rows] == list(range(25))
    np.testing.assert_array_equal(table, ActionSet(5).velocities * SimConfig().vmax)


def test_the_page_names_every_input_and_output_with_its_shape():
    inputs = {r[0].strip("`"): r for r in _rows(_section("Inputs"))[1:] if r[0].startswith("`")}
    outputs = {r[0].strip("`"): r for r in _rows(_section("Outputs"))[1:]}
    config = load_masked_policy(DATA / "policy.pt")[0].config
    assert config.guidance and list(inputs) == list(input_names(config)) and list(outputs) == list(OUTPUTS)
    p, k = config.view_pixels, config.actions.size
    assert [inputs[n][2] for n in input_names(config)] == [f"(B, 4, {p}, {p})", "(B, 3)", "(B, 2)", f"(B, {k})"]
    assert [outputs[n][2] for n in OUTPUTS] == [f"(B, {k})", f"(B, {k})", "(B,)"]
    channels = [r[1] for r in _rows(_section("Inputs")) if r[0].isdigit()]
    assert channels == list(VIEW_CHANNELS)


def test_the_pages_pixel_values_are_the_renderers():
    m = (FINE_VIEW_PIXELS // 25) ** 2
    levels = ", ".join(str((255 * n + m // 2) // m) for n in range(m + 1))
    assert levels in " ".join(_section("Inputs").split())


@pytest.mark.slow
def test_every_name_of_the_exported_graphs_is_on_the_page_and_its_example_runs(exported):
    text = PAGE.read_text(encoding="utf-8")
    for path in exported.values():
        graph = onnx.load(path).graph
        for v in [*graph.input, *graph.output]:
            assert f"| `{v.name}` |" in text, v.name
    example = re.findall(r"```python\n(.*?)```", text, flags=re.S)[-1]
    namespace: dict = {}
    exec(example.replace('"policy.onnx"', repr(str(exported["policy.pt"]))), namespace)  # noqa: S102
    sim = namespace["sim"]
    assert sim.done[0]
    assert (np.linalg.norm(sim.positions[0] - sim.goals[0], axis=-1) <= sim.config.goal_tolerance).all()


@pytest.mark.slow
def test_the_export_command_writes_a_file_the_runner_loads(tmp_path, capsys):
    from narrowpass.cli import main

    out = tmp_path / "policy.onnx"
    assert main(["export", "--onnx", str(out), "--policy", str(DATA / "policy_reference.pt"),
                 "--check-observations", "32"]) == 0
    assert "inputs view, goal, mask" in capsys.readouterr().out
    runner = OnnxPolicy(out)
    assert runner.config == load_masked_policy(DATA / "policy_reference.pt")[0].config
    assert main(["export", "--onnx", str(tmp_path / "p.txt")]) == 1  # refused before any work: not .onnx
    assert ".onnx" in capsys.readouterr().err and not (tmp_path / "p.txt").exists()
