"""The README's results table from the evaluation protocol's saved rows (design section 9, issue 31).

Each ``--run NAME=DIR`` is the ``--out`` folder of one ``narrowpass evaluate`` over many maps
(``--map generated:FAMILY --map-seeds A:B`` or ``--map real``): its ``<map>.<method>.json`` rows
(:mod:`narrowpass.pipelines.map_suite`). Runs of the same method on different map sets are columns
of one row; ``--rename METHOD=LABEL`` names a row (e.g. which checkpoint ``policy`` ran). A cell is
``success (solved/queries) · median length over the robots' own shortest paths · median seconds``;
for real maps the cell is the success over all their crossings, the worst map's success, and how
many maps held a crossing (maps that hold none are evaluated on random queries, counted apart).

``--coverage METHOD --by PLANNER ...`` prints, instead, the target "100 % wherever the fallback's planner
can solve" (issue 31) per column: the queries that at least one of the ``--by`` planners solved in
its own run (with the run's time budget), how many of those ``METHOD`` solved, and how many it
solved where none of them did.

``--cost`` prints, instead, the expert's true cost ``c*`` of the methods' paths (issue 32): per column,
the mean ``c*`` of each method over the queries that every method of the table solved (their count
in brackets), so that methods are compared on the same queries, and the mean of its penalty part,
``c*`` less the path's length: the clearance and proximity terms, the preference of the expert's cost
that the hand reward does not encode (:mod:`narrowpass.experts.cost`). When one of the rows is the expert
itself (``narrowpass evaluate --methods expert``, a row named ``expert`` or ``LABEL expert``), a second
table gives each other row's mean ratio of its ``c*`` to the expert's, query by query, on the same queries.
A run's ``--run COLUMN=DIR=LABEL``
names its rows ``LABEL`` (e.g. the checkpoint that ``policy`` ran; ``LABEL METHOD`` when the folder
holds several methods), so that runs of one method with different checkpoints are rows of their own.

Usage::

    .venv/bin/python benchmarks/protocol_table.py --run walls=results/report/planners/walls \\
        --run corridors=results/report/planners/corridors ... --run real=results/report/real_planners \\
        [--rename policy=shipped] [--coverage policy+fallback --by mstar prioritized rrtconnect]
    .venv/bin/python benchmarks/protocol_table.py --run walls=results/p32/eval/learned_s0/walls=learned \
        --run walls=results/p32/eval/hand_s0/walls=hand ... --cost
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from narrowpass.pipelines.evaluate import QueryResult, summarize


def load_rows(folder: Path, label: str = "") -> dict[str, dict[str, tuple[str, list[QueryResult]]]]:
    """``{method: {map: (kind, rows)}}`` of one run folder; with ``label``, the methods named by it."""
    out: dict[str, dict[str, tuple[str, list[QueryResult]]]] = defaultdict(dict)
    for path in sorted(folder.glob("*.json")):
        block = json.loads(path.read_text())
        out[block["method"]][block["settings"]["map"]] = (block["kind"], [QueryResult(**r) for r in block["rows"]])
    if label:
        return {label if len(out) == 1 else f"{label} {m}": blocks for m, blocks in out.items()}
    return out


def cost_table(table: dict[str, dict[str, dict]], columns: list[str]) -> None:
    """The ``--cost`` table (module docstring)."""
    def priced(m: str, c: str) -> dict[tuple[str, int], tuple[float, float]]:
        real = c.startswith("real")  # as in the results table: real maps' crossings only
        return {(name, r.instance): (r.true_cost, r.true_cost - r.length) for name, (kind, rows) in table[m].get(c, {}).items()
                for r in rows if r.success and math.isfinite(r.true_cost) and (kind == "crossing" or not real)}

    unpriced = sum(r.success and not math.isfinite(r.true_cost) for by_column in table.values()
                   for blocks in by_column.values() for _, rows in blocks.values() for r in rows)
    common = {c: set.intersection(*(set(priced(m, c)) for m in table)) for c in columns}
    print("| method | " + " | ".join(f"{c}: mean c* · its penalty part (queries)" for c in columns) + " |")
    print("|---|" + "---|" * len(columns))
    for m in table:
        cells = []
        for c in columns:
            costs = priced(m, c)
            total, penalty = (np.mean([costs[q][k] for q in common[c]]) for k in (0, 1)) if common[c] else (0, 0)
            cells.append(f"{total:.2f} · {penalty:.2f} ({len(common[c])})" if common[c] else "–")
        print(f"| {m} | " + " | ".join(cells) + " |")
    experts = [m for m in table if m == "expert" or m.endswith(" expert")]
    if experts:  # each method's c* over the expert's, query by query, on the same common queries
        ref = experts[0]
        print("\n| method | " + " | ".join(f"{c}: mean c* / {ref}'s (queries)" for c in columns) + " |")
        print("|---|" + "---|" * len(columns))
        for m in table:
            if m == ref:
                continue
            cells = []
            for c in columns:
                costs, base = priced(m, c), priced(ref, c)
                cells.append(f"{np.mean([costs[q][0] / base[q][0] for q in common[c]]):.3f} ({len(common[c])})"
                             if common[c] else "–")
            print(f"| {m} | " + " | ".join(cells) + " |")
    if unpriced:
        print(f"\n{unpriced} solved queries have no c* (rows from before it was recorded): left out")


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


def coverage(table: dict[str, dict[str, dict]], columns: list[str], method: str, by: list[str]) -> None:
    """The ``--coverage`` table (module docstring)."""
    missing = [m for m in [method, *by] if m not in table]
    if missing:
        raise SystemExit(f"no rows of {', '.join(missing)} in the runs given (methods there: {', '.join(table)})")
    print(f"| column | solvable by {' or '.join(by)} | {method} on those | {method} elsewhere |")
    print("|---|---|---|---|")
    for c in columns:
        real = c.startswith("real")  # as in the results table: real maps' crossings only

        def solved(m: str, c: str = c, real: bool = real) -> set[tuple[str, int]]:
            return {(name, r.instance) for name, (kind, rows) in table[m][c].items() for r in rows
                    if r.success and (kind == "crossing" or not real)}
        queries = {(name, r.instance) for name, (kind, rows) in table[method][c].items() for r in rows
                   if kind == "crossing" or not real}
        solvable = set().union(*(solved(m) for m in by)) & queries
        mine = solved(method)
        hit = len(mine & solvable)
        share = f"{100 * hit / len(solvable):.1f} %" if solvable else "–"
        print(f"| {c} | {len(solvable)}/{len(queries)} | {hit}/{len(solvable)} ({share}) | {len(mine - solvable)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, metavar="COLUMN=DIR[=LABEL]",
                    help="a column and the --out folder of its run (repeat; several runs may share a column), and "
                         "optionally the name of its rows")
    ap.add_argument("--rename", action="append", default=[], metavar="METHOD=LABEL", help="a row's label")
    ap.add_argument("--coverage", metavar="METHOD", help="the coverage table of METHOD (module docstring)")
    ap.add_argument("--by", nargs="+", default=[], metavar="PLANNER", help="with --coverage: the planners whose "
                    "solved queries count as solvable")
    ap.add_argument("--cost", action="store_true", help="the true cost table: mean c* on the queries every row "
                    "solved (module docstring)")
    args = ap.parse_args()
    if bool(args.coverage) != bool(args.by):
        ap.error("--coverage and --by go together")
    columns: list[str] = []
    table: dict[str, dict[str, dict]] = defaultdict(lambda: defaultdict(dict))
    for spec in args.run:
        column, _, rest = spec.partition("=")
        folder, _, label = rest.partition("=")
        if column not in columns:
            columns.append(column)
        for method, blocks in load_rows(Path(folder), label).items():
            table[method][column].update(blocks)
    if args.coverage:
        coverage(table, columns, args.coverage, args.by)
        return
    if args.cost:
        cost_table(table, columns)
        return
    names = dict(spec.partition("=")[::2] for spec in args.rename)
    print("| method | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for method, by_column in table.items():
        cells = [cell(by_column[c], real=c.startswith("real")) if c in by_column else "–" for c in columns]
        print(f"| {names.get(method, method)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
