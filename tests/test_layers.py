"""Layers import one way, down the data flow (docs/architecture.md), read from the import graph of
``src/``: module-level, ``TYPE_CHECKING`` and function-level imports alike, relative ones resolved,
and the ``"module:Class"`` strings that registries import later. No import runs up the layers, no
two files import each other (directly or round a cycle), no function imports a narrowpass module,
and functions import only the optional extras (and the plotting libraries, which only commands
that draw should pay for). Then the behaviour the layering buys: ``import narrowpass`` loads
neither the simulator nor Numba, ``narrowpass plan`` builds no environment and loads no torch, and
the policy planner is known to ``make_planner`` without planning/ naming a layer above it."""

from __future__ import annotations

import ast
import json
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

LAYERS = ("core", "maps", "world", "envs", "planning", "experts", "demos", "irl", "rl", "pipelines", "cli")
"""The subpackages of narrowpass, lowest first: a module may import its own layer's and lower ones'."""

LAZY_IMPORTS = {"torch", "ray", "ompl", "minari", "onnx", "onnxruntime", "google", "stable_baselines3", "tensorboard",
                "matplotlib", "PIL"}
"""What a function may import: the optional extras (each behind its "install the extra" error; ``google``
is protobuf, which the onnx extra brings, for its decode error), and
matplotlib and Pillow (core dependencies, but half a second to import, for commands that draw)."""


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str, package: str = "narrowpass") -> int:
    """The index of ``module``'s layer in :data:`LAYERS`; the package itself sits above them all."""
    parts = module.split(".")
    if parts == [package]:
        return len(LAYERS)
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else -1


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                out.add(id(first.value))
    return out


def import_graph(root: Path) -> tuple[dict[str, set[str]], list[str], list[str]]:
    """For the package at ``root``: ``{module: modules it imports}`` (every kind of import, and
    registry strings), the function-level imports of the package's own modules, and the
    function-level imports of anything outside :data:`LAZY_IMPORTS` (``file:line: name``)."""
    package = root.name
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}

    def resolve(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    local_own, local_other = [], []
    for module, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        docstrings = _docstrings(tree)
        in_function = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(f) if n is not f}
        here = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        edges: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else [])) \
                    if node.level else node.module or ""
                names = [base] + [f"{base}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                text = node.value.partition(":")[0]  # a registry's "module:Class" or an importlib name
                names = [text] if text in files and text != package else []  # not the word "narrowpass"
            else:
                continue
            node_is_import = isinstance(node, (ast.Import, ast.ImportFrom))
            own = {resolve(n) for n in names if n.split(".")[0] == package} - {None}
            # ``from pkg import sub`` names the submodule; ``from pkg import name`` the package
            own = {m for m in own if not any(o != m and o.startswith(m + ".") for o in own)} - {module}
            edges |= own
            if node_is_import and id(node) in in_function:
                where = f"{path.relative_to(root)}:{node.lineno}"
                if own or names[0].split(".")[0] == package:
                    local_own.append(f"{where}: {names[0]}")
                elif names[0].split(".")[0] not in LAZY_IMPORTS:
                    local_other.append(f"{where}: {names[0]}")
        graph[module] = edges
    return graph, local_own, local_other


def upward_imports(graph: dict[str, set[str]], package: str = "narrowpass") -> list[str]:
    out = []
    for module, targets in sorted(graph.items()):
        if layer_of(module, package) < 0:
            out.append(f"{module}: in no layer (add its folder to LAYERS and docs/architecture.md)")
        out += [f"{module} ({LAYERS[layer_of(module, package)]}) -> {t}" for t in sorted(targets)
                if layer_of(t, package) > layer_of(module, package)]
    return out


def file_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one file (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


GRAPH, LOCAL_OWN, LOCAL_OTHER = import_graph(PACKAGE)


def test_every_module_is_in_a_layer_and_no_import_runs_up_the_layers():
    assert upward_imports(GRAPH) == []


def test_no_cycle_between_files():
    assert file_cycles(GRAPH) == []


def test_functions_import_no_narrowpass_module_and_only_the_optional_extras():
    assert LOCAL_OWN == []
    assert LOCAL_OTHER == []


def test_the_checks_find_what_they_must(tmp_path):
    """Each rule above can fail: an upward import at module level, in a function, relative, under
    TYPE_CHECKING or in a registry string; a cycle; a function-level import of a narrowpass module
    and of a module outside the extras. A docstring that names a module is no import."""
    root = tmp_path / "narrowpass"
    for folder in ("core", "planning", "rl"):
        (root / folder).mkdir(parents=True)
        (root / folder / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / "rl" / "policy.py").write_text("X = 1\n")
    (root / "planning" / "bad.py").write_text(
        '"""Mentions narrowpass.rl.policy in prose."""\n'
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from narrowpass.rl.policy import X\n"
        "def f():\n"
        "    from ..rl import policy\n"
        "    import json\n"
        "    import torch\n"
        "REGISTRY = {'policy': ('narrowpass.rl.policy:X', {})}\n")
    (root / "core" / "a.py").write_text("from narrowpass.core import b\n")
    (root / "core" / "b.py").write_text("import narrowpass.core.a\n")
    graph, local_own, local_other = import_graph(root)
    assert graph["narrowpass.planning.bad"] == {"narrowpass.rl.policy"}
    assert upward_imports(graph) == ["narrowpass.planning.bad (planning) -> narrowpass.rl.policy"]
    assert file_cycles(graph) == [["narrowpass.core.a", "narrowpass.core.b"]]
    assert local_own == ["planning/bad.py:6: narrowpass.rl"]
    assert local_other == ["planning/bad.py:7: json"]
    (root / "stray.py").write_text("")
    assert upward_imports(import_graph(root)[0])[-1].startswith("narrowpass.stray: in no layer")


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
               "print(json.dumps([type(env.unwrapped).__name__, list(obs['image'].shape), "
               "'narrowpass.world.sim' in sys.modules]))")
    assert out == ["NarrowPassEnv", [8, 100, 100], True]


def test_plan_command_builds_no_environment():
    """``narrowpass plan`` (no --plot/--gif) resolves its problem below the environments: neither
    PettingZoo nor the env adapters nor torch nor the learners load."""
    out = _run("import json, sys, contextlib, io; from narrowpass.cli import main\n"
               "with contextlib.redirect_stdout(io.StringIO()):\n"
               "    rc = main(['plan', '--planner', 'rrtconnect', '--time', '2'])\n"
               "print(json.dumps([rc, sorted(m for m in sys.modules if m.split('.')[0] in ('pettingzoo', 'torch') "
               "or m.startswith(('narrowpass.envs.pettingzoo', 'narrowpass.envs.gymnasium', 'narrowpass.envs.rollout', "
               "'narrowpass.rl', 'narrowpass.irl', 'narrowpass.pipelines')))]))")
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
    from narrowpass.world.scenarios import CrossingScenario

    grid, spec = resolve_map("narrow_passage")
    model = CollisionModel(grid, 0.4)
    assert resolve_scenario("swap", model, spec).name == "swap"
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


def test_the_policy_planner_comes_from_the_package_entry_point():
    from importlib.metadata import entry_points

    (point,) = [p for p in entry_points(group="narrowpass.planners") if p.name == "policy"]
    assert point.value == "narrowpass.pipelines.policy_planner:PolicyPlanner"
    assert PLANNERS["policy"] == (point.value, {})


def test_plan_and_evaluate_offer_the_policy_planner_without_importing_torch():
    """``plan --help`` lists ``policy`` and the evaluation protocol finds it, but neither imports
    torch nor the planner's module."""
    out = _run("import json, sys, contextlib, io\n"
               "import narrowpass.pipelines.evaluate\n"
               "from narrowpass.planning import PLANNERS\n"
               "evaluate_has = 'policy' in PLANNERS\n"
               "from narrowpass.cli import main\n"
               "text = io.StringIO()\n"
               "with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):\n"
               "    main(['plan', '--help'])\n"
               "print(json.dumps([evaluate_has, 'policy' in text.getvalue().split('--planner')[1],\n"
               "                  [m for m in sys.modules if m == 'torch' or m == 'narrowpass.pipelines.policy_planner']]))")
    assert out == [True, True, []]


def test_make_planner_policy_imports_the_planner_on_first_use():
    out = _run("import json, sys\nfrom narrowpass.planning import make_planner\n"
               "before = 'narrowpass.pipelines.policy_planner' in sys.modules\n"
               "print(json.dumps([before, type(make_planner('policy')).__name__]))")
    assert out == [False, "PolicyPlanner"]


def test_the_core_commands_run_without_torch_and_the_learning_layers_name_their_extra(tmp_path):
    """With torch missing: the commands of the core (plan with a planner, evaluate planners, demos,
    map, episode) run and load nothing of irl/ or rl/; importing any module of those layers is one
    line naming its extra (the package's ``require``), before any of them reaches ``import torch``."""
    code = ("import sys, json, contextlib, io, pkgutil, importlib\n"
            "sys.modules['torch'] = None  # as if torch were not installed\n"
            "from narrowpass.cli import main\n"
            "rcs = []\n"
            "for argv in (['plan', '--planner', 'rrtconnect', '--time', '1'],\n"
            "             ['evaluate', '--methods', 'rrtconnect', '--instances', '1'],\n"
            "             ['demos', '--n', '1', '--candidates', '2', '--time', '1', '--out', 'd.h5'],\n"
            "             ['map', 'narrow_passage'], ['episode', '--out', 'ep', '--steps', '5']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
            "        rcs.append(main(argv))\n"
            "loaded = sorted(m for m in sys.modules if m.startswith(('narrowpass.rl', 'narrowpass.irl')))\n"
            "errors = {}\n"
            "for package, extra in (('rl', 'rl'), ('irl', 'irl')):\n"
            "    path = importlib.util.find_spec('narrowpass.' + package).submodule_search_locations\n"
            "    for info in pkgutil.iter_modules(path, f'narrowpass.{package}.'):\n"
            "        try:\n"
            "            importlib.import_module(info.name)\n"
            "            errors[info.name] = 'imported'\n"
            "        except ImportError as exc:\n"
            "            errors[info.name] = str(exc)\n"
            "print(json.dumps([rcs, loaded, errors]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    rcs, loaded, errors = json.loads(out.stdout.strip().splitlines()[-1])
    assert rcs == [0, 0, 0, 0, 0] and loaded == []
    assert errors and all(
        message == f"narrowpass.{name.split('.')[1]} needs torch, which is not installed: pip install "
                   f"'narrowpass[{name.split('.')[1]}]'" for name, message in errors.items()), errors
