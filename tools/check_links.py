"""Check that every relative link in README.md and docs/*.md resolves in a clone.

A link target must be a file that git tracks or would track (not ignored: nothing under
``results/``), and a ``#fragment`` pointing into a Markdown file must name one of its headings
(GitHub's anchors). External links (``http:``, ``https:``, ``mailto:``) are not checked.

Usage: ``python tools/check_links.py`` (exit status 1 and one line per broken link), or
``broken_links(repo_root)`` from a test.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~)")


def clone_files(root: Path) -> set[str]:
    """Paths (relative, POSIX) that a clone has: tracked, or untracked and not ignored."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=root,
                         check=True, capture_output=True, text=True).stdout
    return {p for p in out.splitlines() if (root / p).is_file()}


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors of a Markdown text."""
    seen: dict[str, int] = {}
    out = set()
    in_fence = False
    for line in markdown.splitlines():
        if FENCE.match(line):
            in_fence = not in_fence
        if in_fence or not line.startswith("#"):
            continue
        text = line.lstrip("#").strip().lower()
        slug = "".join(c for c in text if c.isalnum() or c in " -_").replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def links(markdown: str) -> list[str]:
    """Link targets of a Markdown text, outside code blocks and code spans."""
    found, in_fence = [], False
    for line in markdown.splitlines():
        if FENCE.match(line):
            in_fence = not in_fence
            continue
        if not in_fence:
            found += LINK.findall(re.sub(r"`[^`]*`", "", line))
    return found


def broken_links(root: Path) -> list[str]:
    root = Path(root).resolve()
    files = clone_files(root)
    pages = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    problems = []
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for target in links(text):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):
                continue  # external
            path, _, fragment = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            where = f"{page.relative_to(root)}: {target}"
            try:
                rel = dest.relative_to(root).as_posix()
            except ValueError:
                problems.append(f"{where} (outside the repository)")
                continue
            if rel not in files:
                problems.append(f"{where} ({rel} is not a file a clone has)")
                continue
            if fragment and rel.endswith(".md") and fragment not in anchors(dest.read_text(encoding="utf-8")):
                problems.append(f"{where} (no heading #{fragment} in {rel})")
    return problems


def main() -> int:
    problems = broken_links(Path(__file__).resolve().parent.parent)
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
