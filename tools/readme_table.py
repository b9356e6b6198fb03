"""Write the README's results table from the measured figures in ``docs/results.json``.

The table lies in ``README.md`` between ``<!-- results-table:start -->`` and ``<!-- results-table:end -->``; this
script owns what is between them (a caption naming the machine, then one row per scene).

Usage (from the repository root)::

    python tools/readme_table.py                 # rewrite the table in README.md
    python tools/readme_table.py --check         # exit 1 if README.md's table is not what the results file gives
    python tools/readme_table.py --update-from docs/figures/failures/failures.json   # take a failures.py run's
                                                 # accuracy and s/frame columns into the results file, then rewrite

The results file holds ``machine`` (host, device, Warp version, date), ``caption`` (Markdown), ``columns`` (each a
``key``, a ``header``, an optional Python ``format`` such as ``"{:.4f}"`` and an optional ``align``) and ``rows``
(each a dict with an ``id`` and a value per column key). A value is a number, a string, ``null`` (shown as "–",
not measured) or ``{"at_least": x}`` (a lower bound, shown as "≥" and the number). To add a scene, add a row; to add
a column, add it to ``columns`` and give rows a value under its key (rows without one show "–").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.json"
README = ROOT / "README.md"
START = "<!-- results-table:start -->"
END = "<!-- results-table:end -->"
MISSING = "–"

# failures.json (tools/failures.py) field -> results-file key, for --update-from.
FAILURES_FIELDS = {
    "vertices": "vertices",
    "frames": "frames",
    "mae_worst": "mae_worst",
    "mae_mean": "mae_mean",
    "p95_worst": "p95_worst",
    "loop_seconds_per_frame": "seconds_per_frame",
}


def format_value(value, fmt: str | None) -> str:
    """One table cell: ``None`` as "–", ``{"at_least": x}`` as "≥" and x, else ``fmt.format(value)``."""
    if value is None:
        return MISSING
    if isinstance(value, dict):
        if set(value) != {"at_least"}:
            raise ValueError(f"a value object must be {{'at_least': x}}, got {value!r}")
        return "≥" + format_value(value["at_least"], fmt)
    if fmt is None:
        return str(value)
    return fmt.format(value)


def render(results: dict) -> str:
    """The Markdown between the markers (without them): caption line, blank line, table."""
    machine = results["machine"]
    caption = (
        f"Measured on a {machine['host']}, device `{machine['device']}`, Warp {machine['warp']} "
        f"({machine['date']}). {results['caption']}"
    )
    columns = results["columns"]
    # Wrapped as the rest of the README is (120 columns); Markdown joins the lines again.
    caption = textwrap.fill(caption, width=120, break_long_words=False, break_on_hyphens=False)
    lines = [caption, "", "| " + " | ".join(c["header"] for c in columns) + " |"]
    lines.append("|" + "|".join("---" if c.get("align") == "left" else "---:" for c in columns) + "|")
    for row in results["rows"]:
        cells = [format_value(row.get(c["key"]), c.get("format")) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def replace_table(readme: str, table: str) -> str:
    """``readme`` with the text between the markers replaced by ``table``."""
    start, end = readme.find(START), readme.find(END)
    if start < 0 or end < start:
        raise ValueError(f"README.md lacks the markers {START} ... {END}")
    return readme[: start + len(START)] + "\n" + table + "\n" + readme[end:]


def update_from_failures(results: dict, failures: list[dict], method: str) -> list[str]:
    """Copy a failures.py run's figures for ``method`` into rows with the same ``id``; returns the ids updated."""
    rows = {row["id"]: row for row in results["rows"]}
    updated = []
    for record in failures:
        if record.get("method") != method or record["scene"] not in rows:
            continue
        row = rows[record["scene"]]
        for field, key in FAILURES_FIELDS.items():
            if field in record:
                row[key] = record[field]
        truth, noise = record.get("temporal_truth_rms"), record.get("noise_temporal_rms")
        # A run without a second reference has no estimate (NaN): the row keeps the ratio it had.
        if truth is not None and noise and math.isfinite(truth) and math.isfinite(noise):
            row["temporal_ratio"] = truth / noise
        updated.append(record["scene"])
    return updated


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="results file (default: docs/results.json)")
    parser.add_argument("--readme", type=Path, default=README, help="README to rewrite (default: README.md)")
    parser.add_argument("--check", action="store_true", help="only check that the README's table is up to date")
    parser.add_argument("--update-from", type=Path, metavar="FAILURES_JSON", help="a tools/failures.py failures.json")
    parser.add_argument("--method", default="default", help="method label to take from --update-from")
    args = parser.parse_args(argv)
    try:
        results = json.loads(args.results.read_text(encoding="utf-8"))
        if args.update_from is not None:
            failures = json.loads(args.update_from.read_text(encoding="utf-8"))
            updated = update_from_failures(results, failures, args.method)
            args.results.write_text(json.dumps(results, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
            print(f"updated {', '.join(updated) or 'no rows'} in {args.results}")
        readme = args.readme.read_text(encoding="utf-8")
        expected = replace_table(readme, render(results))
    except (OSError, ValueError, KeyError) as error:
        print(f"readme_table: {error}", file=sys.stderr)
        return 1
    if args.check:
        if expected != readme:
            print(
                f"{args.readme}: the results table differs from {args.results}; run tools/readme_table.py",
                file=sys.stderr,
            )
            return 1
        return 0
    if expected != readme:
        args.readme.write_text(expected, encoding="utf-8")
        print(f"rewrote the results table in {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
