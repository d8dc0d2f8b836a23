"""Layers import one way, down the data flow (the README's code map): planning and IRL import nothing from RL,
resolving a problem needs no environment, and ``import narrowpass`` loads neither the simulator
nor Numba."""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import narrowpass
from narrowpass.core.errors import ConfigError
from narrowpass.planning import PLANNERS, RRT, RRTConnect, make_planner, register_planner
from narrowpass.world.problems import draw_problem, resolve_map, resolve_scenario

PACKAGE = Path(narrowpass.__file__).resolve().parent
RL = re.compile(r"\bnarrowpass\.rl\b")


def _docstrings(tree: ast.AST) -> set[int]:
    """``id``s of the module, class and function docstring nodes of ``tree``."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                out.add(id(first.value))
    return out


def references_to(folder: Path, pattern: re.Pattern, package: str = "narrowpass") -> list[str]:
    """Every import (module level or inside a function, relative ones resolved as if ``folder``
    were the subpackage ``package.<folder name>``) of a module matching ``pattern`` in the Python
    files under ``folder``, and every string constant that names one (a lazy ``"module:Class"`` or
    ``importlib`` target), docstrings aside: ``file:line: name``."""
    found = []
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        docstrings = _docstrings(tree)
        here = [package, *path.relative_to(folder.parent).with_suffix("").parts]  # the module's dotted name
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[:len(here) - node.level] + ([node.module] if node.module else [])) if node.level \
                    else node.module
                names = [base] + [f"{base}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                names = [node.value]
            found += [f"{path.name}:{node.lineno}: {name}" for name in names if pattern.search(name)]
    return found


@pytest.mark.parametrize("layer", ["planning", "irl"])
def test_planning_and_irl_import_nothing_from_rl(layer):
    assert references_to(PACKAGE / layer, RL) == []


def test_the_reference_check_finds_lazy_imports_and_registry_strings(tmp_path):
    """The check above can fail: a function-level import, ``import narrowpass.rl``, ``from
    narrowpass import rl``, a relative import and a registry string are each found; a docstring
    that mentions the module is not."""
    layer = tmp_path / "planning"
    layer.mkdir()
    (layer / "bad.py").write_text(
        '"""Mentions narrowpass.rl.policy in prose."""\n'
        "def f():\n"
        "    from narrowpass.rl.policy import load_policy\n"
        "    import narrowpass.rl\n"
        "    from narrowpass import rl\n"
        "    from ..rl import policy\n"
        "REGISTRY = {'policy': ('narrowpass.pipelines.policy_planner:PolicyPlanner', {})}\n")
    found = references_to(layer, RL)
    assert [f.split(":")[1] for f in found] == ["3", "3", "4", "5", "6", "6", "7"], found


def test_problems_layer_is_below_the_environments():
    """``narrowpass.world.problems`` imports neither the simulator, nor the environments, nor what sits above them."""
    below_envs = re.compile(r"^(narrowpass\.(envs|sim|rollout|planning|demos|irl|rl)|pettingzoo|gymnasium)\b")
    tree = ast.parse((PACKAGE / "world/problems.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert {m for m in imported if below_envs.match(m)} == set(), imported


def _run(code: str) -> object:
    """The JSON that the last line of ``python -c code``'s output holds (a fresh interpreter)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_narrowpass_leaves_the_simulator_and_numba_out():
    loaded = _run("import json, sys, narrowpass; "
                  "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'torch', 'pettingzoo') "
                  "or m in ('narrowpass.world.sim', 'narrowpass.world.geometry', 'narrowpass.envs.gymnasium'))))")
    assert loaded == []


def test_gymnasium_make_works_after_a_bare_import_narrowpass():
    out = _run("import json, sys, gymnasium, narrowpass; "
               "from narrowpass.envs.registration import ENV_ID; "
               "env = gymnasium.make(ENV_ID); obs, _ = env.reset(seed=0); "
               "print(json.dumps([type(env.unwrapped).__name__, list(obs['image'].shape), 'narrowpass.world.sim' in sys.modules]))")
    assert out == ["NarrowPassEnv", [8, 100, 100], True]


def test_plan_command_builds_no_environment():
    """``narrowpass plan`` (no --plot/--gif) resolves its problem below the environments: neither
    PettingZoo nor the env adapters nor torch (the policy planner is registered lazily) load."""
    out = _run("import json, sys, contextlib, io; from narrowpass.cli import main\n"
               "with contextlib.redirect_stdout(io.StringIO()):\n"
               "    rc = main(['plan', '--planner', 'rrtconnect', '--time', '2'])\n"
               "print(json.dumps([rc, sorted(m for m in sys.modules if m.split('.')[0] in ('pettingzoo', 'torch') "
               "or m.startswith(('narrowpass.envs.pettingzoo', 'narrowpass.envs.gymnasium', 'narrowpass.envs.rollout', "
               "'narrowpass.rl.')))]))")
    assert out == [0, []]


@pytest.mark.parametrize("scenario,seed", [("swap", 0), ("follow", 3), ("random", 7)])
def test_draw_problem_is_the_problem_the_environment_resets_to(scenario, seed):
    from narrowpass.envs.pettingzoo import NarrowPassParallelEnv
    from narrowpass.world.sim import SimConfig

    config = SimConfig(absorbing_goal=False)
    env = NarrowPassParallelEnv(scenario=scenario, config=config)
    env.reset(seed=seed)
    drawn = draw_problem("narrow_passage", scenario, seed, robot_size=config.robot_size, margin=config.margin,
                         goal_tolerance=config.goal_tolerance)
    np.testing.assert_array_equal(drawn.starts, env.sim.positions[0])
    np.testing.assert_array_equal(drawn.goals, env.sim.goals[0])
    assert drawn.scenario == env.world.scenario
    assert drawn.grid.fingerprint() == env.world.grid.fingerprint()


def test_resolve_scenario_names_what_is_wrong():
    from narrowpass.world.geometry import CollisionModel

    grid, spec = resolve_map("narrow_passage")
    model = CollisionModel(grid, 0.4)
    assert resolve_scenario("swap", model, spec).name == "swap"
    from narrowpass.world.scenarios import CrossingScenario

    assert resolve_scenario("swap", model, None) == CrossingScenario("swap")  # any other map: a crossing
    with pytest.raises(ConfigError, match="unknown scenario 'diagonal'"):
        resolve_scenario("diagonal", model, spec)


def test_register_planner_is_idempotent_and_refuses_a_taken_name(monkeypatch):
    monkeypatch.setattr("narrowpass.planning.PLANNERS", dict(PLANNERS))
    from narrowpass import planning

    register_planner("rrt", RRT)  # the same entry again: nothing happens
    register_planner("lazy-rrt", "narrowpass.planning.rrt:RRTConnect", {"simplify": False})
    planner = make_planner("lazy-rrt")
    assert isinstance(planner, RRTConnect) and planner.simplify is False
    with pytest.raises(ConfigError, match="'rrt' is already registered"):
        register_planner("rrt", RRTConnect)
    assert planning.PLANNERS["rrt"][0] is RRT


def test_the_policy_planner_registers_from_the_rl_layer(monkeypatch):
    from narrowpass import planning
    from narrowpass.rl import register_planners  # importing narrowpass.rl registers it once

    monkeypatch.setattr("narrowpass.planning.PLANNERS", {k: v for k, v in PLANNERS.items() if k != "policy"})

    with pytest.raises(ConfigError, match="unknown planner 'policy'"):
        make_planner("policy")
    register_planners()
    register_planners()  # idempotent
    assert planning.PLANNERS["policy"] == ("narrowpass.pipelines.policy_planner:PolicyPlanner", {})


def test_plan_and_evaluate_offer_the_policy_planner_without_importing_torch():
    """``plan --help`` lists ``policy`` and ``evaluate_method("policy", ...)`` finds it, but the
    registration imports neither torch nor the planner's module."""
    out = _run("import json, sys, contextlib, io\n"
               "import narrowpass.pipelines.evaluate\n"
               "from narrowpass.planning import PLANNERS\n"
               "evaluate_has = 'policy' in PLANNERS\n"
               "from narrowpass.cli import build_parser\n"
               "parser = build_parser()\n"
               "chosen = parser.parse_args(['plan', '--planner', 'policy']).planner\n"
               "text = io.StringIO()\n"
               "with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):\n"
               "    parser.parse_args(['plan', '--help'])\n"
               "print(json.dumps([evaluate_has, chosen, 'policy' in text.getvalue().split('--planner')[1],\n"
               "                  [m for m in sys.modules if m == 'torch' or m == 'narrowpass.pipelines.policy_planner']]))")
    assert out == [True, "policy", True, []]


def test_importing_the_policy_planner_registers_it():
    code = ("import narrowpass.pipelines.policy_planner\nfrom narrowpass.planning import make_planner\n"
            "print(type(make_planner('policy')).__name__)")
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "PolicyPlanner"
