"""The install the README names is pinned: every requirement of pyproject.toml (core and every
extra), and every package those pull in, has one exact ``==`` pin in constraints.txt, and the
environment the suite runs in holds exactly those versions. A range left unpinned lets a registry
release turn a fresh clone red with no commit (hypothesis 6.177.3 did)."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
CONSTRAINTS = ROOT / "constraints.txt"


def read_pins(path: Path) -> dict[str, str]:
    """``{canonical name: version}`` of the ``name==version`` lines of a constraints file; any other
    non-comment line (a range, a URL, an editable) is an error."""
    pins: dict[str, str] = {}
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([0-9][0-9A-Za-z.+!-]*)", line)
        if match is None:
            raise ValueError(f"{path.name}:{number}: {raw!r} is not an exact pin (name==version)")
        name = canonicalize_name(match[1])
        if name in pins:
            raise ValueError(f"{path.name}:{number}: {match[1]} is pinned twice")
        pins[name] = match[2]
    return pins


def project_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project.get("optional-dependencies", {})
    return [Requirement(text) for text in project["dependencies"] + [r for group in extras.values() for r in group]]


def installed_closure(requirements: list[Requirement]) -> set[str]:
    """The canonical names of the installed distributions the requirements pull in, transitively
    (markers evaluated for this interpreter, extras followed)."""
    seen: set[str] = set()
    todo = [(req, frozenset(req.extras)) for req in requirements]
    while todo:
        req, extras = todo.pop()
        name = canonicalize_name(req.name)
        if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in (extras or {""})):
            continue
        if name == "narrowpass":  # a self-referencing extra
            continue
        key = f"{name}[{','.join(sorted(extras))}]"
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            continue  # reported by the test below as unpinned-and-missing if it matters
        for text in dist.requires or []:
            sub = Requirement(text)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in (extras or {""})):
                todo.append((sub, frozenset(sub.extras)))
    return {key.split("[")[0] for key in seen}


def test_read_pins_refuses_ranges_and_repeats(tmp_path):
    good = tmp_path / "good.txt"
    good.write_text("# header\nNumPy==2.4.6\ntorch==2.13.0  # CPU build\n")
    assert read_pins(good) == {"numpy": "2.4.6", "torch": "2.13.0"}
    for text, words in (("numpy>=1.26\n", "not an exact pin"), ("numpy==2.4.6\nnumpy==2.4.5\n", "pinned twice")):
        bad = tmp_path / "bad.txt"
        bad.write_text(text)
        with pytest.raises(ValueError, match=words):
            read_pins(bad)


def test_every_requirement_and_what_it_pulls_in_is_pinned_exactly():
    pins = read_pins(CONSTRAINTS)
    needed = installed_closure(project_requirements())
    assert sorted(needed - set(pins)) == [], "not in constraints.txt: run `make lock`"
    for req in project_requirements():
        name = canonicalize_name(req.name)
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"constraints.txt pins {req.name}=={pins[name]}, outside pyproject's {req}"


def test_the_suite_runs_on_the_pinned_versions():
    pins = read_pins(CONSTRAINTS)
    wrong = []
    for name in installed_closure(project_requirements()):
        version, pinned = metadata.version(name), pins.get(name, "nothing")
        # the local label of the CPU build (2.13.0+cpu) is not part of the pin (PEP 440)
        if version.split("+")[0] != pinned.split("+")[0]:
            wrong.append(f"{name} {version} (pinned {pinned})")
    assert wrong == [], "installed without constraints.txt? " + ", ".join(sorted(wrong))
