"""The README and docs/ as a reader of a fresh clone meets them."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _check_links():
    spec = importlib.util.spec_from_file_location("check_links", ROOT / "tools" / "check_links.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_relative_link_resolves_in_a_clone():
    assert _check_links().broken_links(ROOT) == []


def test_the_link_checker_catches_a_link_into_results_and_a_bad_anchor(tmp_path):
    import subprocess

    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / ".gitignore").write_text("results/\n")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text("# A page\n\n## Section one\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "table.md").write_text("x\n")
    (tmp_path / "README.md").write_text(
        "[ok](docs/page.md#section-one) [gone](results/table.md) [anchor](docs/page.md#no-such) [none](docs/x.md)\n")
    broken = _check_links().broken_links(tmp_path)
    text = "\n".join(map(str, broken))
    assert len(broken) == 3, text
    assert "results/table.md" in text and "no-such" in text and "docs/x.md" in text


def test_the_readme_stays_short_and_lists_every_command():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme) <= 15_000
    from narrowpass.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    table = readme.split("## Commands", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"^\| `([a-z-]+)", table, flags=re.M))
    assert listed == set(sub.choices), (listed, set(sub.choices))


def test_every_picture_in_docs_is_used():
    """A picture in docs/ is shown by the README, a manual or a results page (docs/results/ shows
    those of docs/ as ``../name``)."""
    texts = "\n".join(p.read_text(encoding="utf-8") for p in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))])
    pictures = [p for p in (ROOT / "docs").iterdir() if p.suffix in {".png", ".gif", ".svg", ".jpg"}]
    unused = [p.name for p in pictures if not any(f"]({prefix}{p.name})" in texts for prefix in ("", "docs/", "../"))]
    assert unused == []


def test_every_command_shown_parses():
    """Every ``narrowpass`` command of the README and the manuals parses against the command line
    (the results pages record commands as they were run, on the code of their day)."""
    from narrowpass.cli import build_parser

    assert _check_links().unparsable_commands(ROOT, build_parser()) == []


def test_the_command_checker_catches_an_unknown_option_and_a_missing_argument(tmp_path):
    from narrowpass.cli import build_parser

    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text(
        "Run `narrowpass plan --map M --scenario S --planner P --no-such-option 3`.\n\n"
        "```bash\nnarrowpass irl --out r.pt \\\n    --samples 8   # no --demos\n"
        "narrowpass map narrow_passage --plot m.png\n```\n\n"
        "## Commands\n\n| command | what |\n|---|---|\n| `train --algo ppo\\|bc --reward hand --out DIR` | ok |\n")
    (tmp_path / "docs" / "page.md").write_text("`narrowpass episode --map M --scenario\nS --policy walk --out DIR`\n")
    (tmp_path / "docs" / "results").mkdir()
    (tmp_path / "docs" / "results" / "old.md").write_text("`narrowpass train --learner sb3 --no-such-option`\n")
    broken = _check_links().unparsable_commands(tmp_path, build_parser())
    text = "\n".join(broken)
    assert len(broken) == 3, text
    assert "--no-such-option" in text and "--demos" in text and "walk" in text and "old.md" not in text


def test_architecture_lists_every_folder_and_module():
    """docs/architecture.md has one line per folder and per module of src/narrowpass, and no other."""
    import narrowpass

    package = Path(narrowpass.__file__).resolve().parent
    page = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    tree = page.split("## The tree", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"^\| `([^`]+)` \|", tree, flags=re.M))
    present = {p.relative_to(package).as_posix() for p in package.rglob("*.py")}
    present |= {p.relative_to(package).as_posix() + "/" for p in package.iterdir() if p.is_dir() and p.name != "__pycache__"}
    inits = {f"{folder}__init__.py" for folder in present if folder.endswith("/")}
    present -= inits - listed  # a folder's line stands for its __init__.py unless that has its own
    assert sorted(listed - present) == [], "docs/architecture.md lists these, which src/narrowpass does not have"
    assert sorted(present - listed) == [], "src/narrowpass has these, which docs/architecture.md does not list"
