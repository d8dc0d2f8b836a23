"""Check the README and docs/ as a reader of a fresh clone meets them.

* Every relative link in README.md and docs/**/*.md resolves in a clone: a link target must be a
  file that git tracks or would track (not ignored: nothing under ``results/``), and a
  ``#fragment`` pointing into a Markdown file must name one of its headings (GitHub's anchors).
  External links (``http:``, ``https:``, ``mailto:``) are not checked.
* Every ``narrowpass`` command shown in the README and the manuals (docs/*.md) parses against the
  command line's parser, as ``narrowpass COMMAND --help`` documents it. The results pages
  (docs/results/) are records of commands as they were run, on the code of their day, and are not
  checked. Placeholders of the README's command table (``M``, ``S``, ``P``, ``DIR``, ``N``, ...)
  stand for a value of their option, ``a|b`` for its first alternative, ``[...]`` for optional
  parts.

Usage: ``python tools/check_links.py`` (exit status 1 and one line per broken link or command), or
``broken_links(repo_root)`` and ``unparsable_commands(repo_root, parser)`` from a test.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~)")
COMMAND = re.compile(r"^(?:\S*/)?narrowpass\s+[a-z]")
# A placeholder of the README's command table, by the value it stands for.
PLACEHOLDERS = {"M": "narrow_passage", "S": "swap", "P": "rrtconnect", "DIR": "results/out", "N": "1", "E": "1",
                "D": "d.h5", "B.h5": "b.h5", "CHECKPOINT": "policy.pt", "FILE": "f", "A:B": "0:1"}
INT_OPTIONS = {"--seed"}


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


def pages(root: Path) -> list[Path]:
    """README.md and every Markdown page under docs/."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def broken_links(root: Path) -> list[str]:
    root = Path(root).resolve()
    files = clone_files(root)
    problems = []
    for page in pages(root):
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


def commands(markdown: str) -> list[str]:
    """The ``narrowpass`` commands of a Markdown text: lines of code blocks (continuation lines
    joined, comments dropped), code spans of its prose (a span may run over a line break), and the
    first cell of each row of a ``## Commands`` table (a subcommand and its options)."""
    found: list[str] = []
    in_fence, block, prose, section = False, "", [], ""
    for line in markdown.splitlines() + [""]:
        if FENCE.match(line):
            in_fence = not in_fence
            continue
        if in_fence:
            block += line.rstrip()
            if block.endswith("\\"):
                block = block[:-1] + " "
                continue
            found.append(re.sub(r"\s+#.*$", "", block).strip())
            block = ""
            continue
        if line.startswith("#"):
            section = line.lstrip("#").strip().lower()
        if section == "commands" and line.startswith("| `"):
            cell = line.split("` |", 1)[0][3:].replace("\\|", "|")
            found.append("narrowpass " + cell)
            continue
        if line.strip():
            prose.append(line.strip())
            continue
        found += re.findall(r"`([^`]+)`", " ".join(prose))
        prose = []
    # a bare "narrowpass CMD" names the command in prose; a command to run has arguments
    return [c.strip() for c in found if COMMAND.match(c.strip()) and len(c.split()) > 2]


def command_argv(command: str) -> list[str]:
    """The arguments of a shown command for the parser: the program name dropped, optional parts
    ``[...]`` kept, ``a|b`` taken as ``a``, placeholders given a value of their kind."""
    words = shlex.split(command.replace("[", " ").replace("]", " "))[1:]
    argv: list[str] = []
    for word in words:
        if "|" in word and not word.startswith("-"):
            word = word.split("|", 1)[0]
        if argv and argv[-1] in INT_OPTIONS and not word.lstrip("-").isdigit():
            word = "0"
        argv.append(PLACEHOLDERS.get(word, word))
    return argv


def unparsable_commands(root: Path, parser: argparse.ArgumentParser) -> list[str]:
    """``page: command (the parser's error)`` for every shown command that ``parser`` refuses."""
    root = Path(root).resolve()
    manuals = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    problems = []
    for page in manuals:
        for command in commands(page.read_text(encoding="utf-8")):
            err = io.StringIO()
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                    parser.parse_args(command_argv(command))
            except SystemExit as stop:
                if stop.code:
                    message = err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else f"exit {stop.code}"
                    problems.append(f"{page.relative_to(root)}: {command} ({message})")
    return problems


def main() -> int:
    root = Path(__file__).resolve().parent.parent
    problems = broken_links(root)
    try:
        from narrowpass.cli import build_parser
    except ImportError as exc:  # run outside the project's environment: links only
        print(f"commands not checked: {exc}", file=sys.stderr)
    else:
        problems += unparsable_commands(root, build_parser())
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
