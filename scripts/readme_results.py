#!/usr/bin/env python3
"""Splice the README's results block (<!-- results:begin --> ... <!-- results:end -->) from
results/results.json (gran_eval.results.readme_block; the placeholder when the file is
absent). `--check` only compares and exits 1 when they disagree.

  python scripts/readme_results.py [--results results/results.json] [--readme README.md]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from gran_eval.results import ResultsError, readme_block, readme_section, splice_readme

    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", default=str(ROOT / "results" / "results.json"))
    p.add_argument("--readme", default=str(ROOT / "README.md"))
    p.add_argument("--check", action="store_true", help="compare only")
    args = p.parse_args(argv)
    path = Path(args.results)
    doc = json.loads(path.read_text()) if path.is_file() else None
    readme = Path(args.readme)
    text = readme.read_text()
    try:
        if args.check:
            same = readme_section(text) == readme_block(doc)
            print(f"{readme}: results block {'agrees with' if same else 'differs from'} {path}")
            return 0 if same else 1
        new = splice_readme(text, doc)
    except ResultsError as err:
        print(f"readme_results: {err}", file=sys.stderr)
        return 2
    if new != text:
        readme.write_text(new)
    print(f"{readme}: results block from {path if doc else 'nothing (placeholder)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
