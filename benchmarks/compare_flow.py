"""Benchmark: the flow-function comparison of section 4.4.2 on the bundled data.

Runs ``kneeid compare-flow`` (theoretical, ISO 6358:1989, extended, ISO 6358-1:2013, each with
constant and Pugi Cd) on ``data/default.h5`` and writes comparison.{md,csv,json} and the
figures to ``--out`` (default ``benchmarks/results/compare_flow``). The bundled data were
generated with the extended model and constant Cd (cracking ratio a < 1 at small openings).

    python benchmarks/compare_flow.py [--out DIR] [--max-steps 8]
"""

import argparse
import sys
from pathlib import Path

from kneeid.cli import main as kneeid_main

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default=str(ROOT / "data" / "default.h5"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "compare_flow"))
    ap.add_argument("--max-steps", default="8")
    a = ap.parse_args()
    sys.exit(kneeid_main(["compare-flow", a.file, "--out", a.out, "--max-steps", a.max_steps]))


if __name__ == "__main__":
    main()
