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
    texts = "\n".join(p.read_text(encoding="utf-8") for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])
    pictures = [p for p in (ROOT / "docs").iterdir() if p.suffix in {".png", ".gif", ".svg", ".jpg"}]
    unused = [p.name for p in pictures if f"]({p.name})" not in texts and f"](docs/{p.name})" not in texts]
    assert unused == []
