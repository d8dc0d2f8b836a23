"""The README's results table from the evaluation protocol's saved rows (design section 9, issue 31).

Each ``--run NAME=DIR`` is the ``--out`` folder of one ``narrowpass evaluate`` over many maps
(``--map generated:FAMILY --map-seeds A:B`` or ``--map real``): its ``<map>.<method>.json`` rows
(:mod:`narrowpass.pipelines.map_suite`). Runs of the same method on different map sets are columns
of one row; ``--rename METHOD=LABEL`` names a row (e.g. which checkpoint ``policy`` ran). A cell is
``success (solved/queries) · median length over the robots' own shortest paths · median seconds``;
for real maps the cell is the success over all their crossings, the worst map's success, and how
many maps held a crossing (maps that hold none are evaluated on random queries, counted apart).

Usage::

    .venv/bin/python benchmarks/protocol_table.py --run walls=results/report/planners/walls \\
        --run corridors=results/report/planners/corridors ... --run real=results/report/real_planners \\
        [--rename policy=shipped] [--markdown]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from narrowpass.pipelines.evaluate import QueryResult, summarize


def load_rows(folder: Path) -> dict[str, dict[str, tuple[str, list[QueryResult]]]]:
    """``{method: {map: (kind, rows)}}`` of one run folder."""
    out: dict[str, dict[str, tuple[str, list[QueryResult]]]] = defaultdict(dict)
    for path in sorted(folder.glob("*.json")):
        block = json.loads(path.read_text())
        out[block["method"]][block["settings"]["map"]] = (block["kind"], [QueryResult(**r) for r in block["rows"]])
    return out


def cell(blocks: dict[str, tuple[str, list[QueryResult]]], real: bool) -> str:
    """One column's cell (module docstring) from :func:`~narrowpass.pipelines.evaluate.summarize` of its rows."""
    crossing = {m: rows for m, (kind, rows) in blocks.items() if kind == "crossing"}
    rows = [r for rs in (crossing.values() if real else [r for _, r in blocks.values()]) for r in rs]
    if not rows:
        return "–"
    s = summarize(rows)
    solved = round(s["success_rate"] * s["queries"])
    text = (f"{100 * s['success_rate']:.1f} % ({solved}/{s['queries']}) · {s['relative_length']:.2f} · "
            f"{s['seconds']:.2f} s")
    if real:
        worst = min(100 * summarize(rs)["success_rate"] for rs in crossing.values())
        text += f"; worst of {len(crossing)} maps {worst:.0f} %"
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, metavar="COLUMN=DIR",
                    help="a column and the --out folder of its run (repeat; several runs may share a column)")
    ap.add_argument("--rename", action="append", default=[], metavar="METHOD=LABEL", help="a row's label")
    args = ap.parse_args()
    columns: list[str] = []
    table: dict[str, dict[str, dict]] = defaultdict(lambda: defaultdict(dict))
    for spec in args.run:
        column, _, folder = spec.partition("=")
        if column not in columns:
            columns.append(column)
        for method, blocks in load_rows(Path(folder)).items():
            table[method][column].update(blocks)
    names = dict(spec.partition("=")[::2] for spec in args.rename)
    print("| method | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for method, by_column in table.items():
        cells = [cell(by_column[c], real=c.startswith("real")) if c in by_column else "–" for c in columns]
        print(f"| {names.get(method, method)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
