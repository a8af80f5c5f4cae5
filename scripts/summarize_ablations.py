"""
Table and bar chart of the single-seed SEMDICE ablations in ``benchmarks/ablations/``.

Each ablation is one output file of ``scripts/benchmark_urlb.py`` (``--output``), named
``<domain>_<setting>.json``; this reads the SEMDICE settings each one ran with from its ``config``,
so the table says what was run, not what a file name claims. ``--reference`` adds rows from the
main benchmark's output (same budget, same seed) for comparison.

    python scripts/summarize_ablations.py
    python scripts/summarize_ablations.py --reference benchmarks/urlb_pretrain_10k.json

Writes ``benchmarks/ablations.png`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sb3_semdice.experiments.ablations import plot_ablations, rows_of

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--folder", type=Path, default=ROOT / "benchmarks" / "ablations")
    parser.add_argument("--reference", type=Path, nargs="*", default=[], help="benchmark outputs to add for comparison")
    parser.add_argument("--plot", type=Path, default=ROOT / "benchmarks" / "ablations.png")
    args = parser.parse_args(argv)
    files = sorted(args.folder.glob("*.json"))
    if not files:
        raise SystemExit(f"error: no ablation files in {args.folder}")
    rows = [row for path in files for row in rows_of(path, ("semdice",), ROOT)]
    rows += [row for path in args.reference for row in rows_of(path, ("semdice", "apt", "random"), ROOT)]
    rows.sort(key=lambda row: (row["domain"], row["method"] != "semdice", -row["final"]))

    print("| domain | method | setting | steps | final entropy | best after learning starts | step 0 | file |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['domain']} | {row['method']} | {row['setting']} | {row['steps']} | {row['final']:.1f} | "
            f"{row['best']:.1f} | {row['untrained']:.1f} | `{row['file']}` |"
        )
    plot_ablations(rows, args.plot)
    print(f"\nwrote {args.plot}")
    return rows


if __name__ == "__main__":
    main()
