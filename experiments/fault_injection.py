"""Fault injection: run the kneeid command line on a directory of bad and good files and
report how many were handled correctly (exit status, one clear line naming file, test and
field, no traceback, input unchanged).

    python experiments/fault_injection.py [--dir DIR] [--subprocess] [--json OUT]
"""

import argparse
import json
import tempfile
from pathlib import Path

import jax

from kneeid.faults import run_suite


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=None, help="where to write the bad files (default: a temporary folder)")
    ap.add_argument("--subprocess", action="store_true", help="run each case as a separate `kneeid` process")
    ap.add_argument("--json", default=None, help="write the per-case results here")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    with tempfile.TemporaryDirectory() as tmp:
        report = run_suite(Path(args.dir or tmp), in_process=not args.subprocess)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    raise SystemExit(0 if report["handled"] == report["cases"] else 1)


if __name__ == "__main__":
    main()
