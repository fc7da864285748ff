"""Diagnosis on the real seal-friction recordings of Zillen, Vallery and Smit (TU Delft 2021,
CC0): per seal, the thesis's pressure-independent Stribeck friction is fitted across all
pressures at once (driven piston, F = F_p - F_f(v)), then ``kneeid.diagnose`` looks for what
it leaves out among the candidates that act on a driven piston.

    python experiments/zillen_diagnosis.py [../shared/real-data/zillen-seal-friction] [--out out/zillen_diagnosis]

Prints, per seal, the ranking, the conclusion and the force MAE before/after (fitted and
held-out pressures); writes each seal's report folder and ``summary.json``.
"""

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from kneeid.batch import use_cpu_cores  # noqa: E402

use_cpu_cores()  # one host CPU device per core, before JAX starts its backend

from kneeid.diagnose import diagnose  # noqa: E402
from kneeid.importers import ZILLEN_NAME, import_zillen  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", nargs="?", default=str(Path(__file__).resolve().parents[2] / "shared" / "real-data" / "zillen-seal-friction"))
    ap.add_argument("--out", default="out/zillen_diagnosis")
    ap.add_argument("--seals", nargs="*", default=None,
                    help="seal names (the <seal> of <seal>_<p>bar.csv); default: every seal in the folder")
    ap.add_argument("--max-steps", type=int, default=20)
    a = ap.parse_args()
    folder = Path(a.folder)
    if not folder.is_dir():
        sys.exit(f"{folder}: not found")
    by_seal = {}
    for f in sorted(folder.glob("*bar.csv")):
        m = ZILLEN_NAME.match(f.stem)
        if m:
            by_seal.setdefault(m.group(1), []).append(f)
    seals = a.seals or sorted(by_seal)
    missing = [s for s in seals if s not in by_seal]
    if not seals or missing:
        sys.exit(f"{folder}: no <seal>_<p>bar.csv files" + (f" for {missing}" if missing else ""))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for seal in seals:
        rec = import_zillen(by_seal[seal])
        rep = diagnose(rec, out / seal, max_steps=a.max_steps, candidate_steps=8,
                       log=lambda s, seal=seal: print(f"[{seal}] {s}", flush=True))
        acc = [f for f in rep["findings"] if f["accepted"] and f["effect"] != "none"]
        summary[seal] = {"conclusion": rep["conclusion"],
                         "ranking": [(f["effect"], f.get("score")) for f in sorted(rep["findings"], key=lambda f: f["rank"])],
                         "improvement": acc[0].get("improvement") if acc else None,
                         "parameters": acc[0].get("parameters") if acc else None,
                         "uncertainty": acc[0].get("uncertainty") if acc else None,
                         "split": rep["split"], "seconds": rep["seconds"]}
        print(f"[{seal}] conclusion {rep['conclusion']}; {summary[seal]['improvement']}", flush=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    print(f"wrote {out / 'summary.json'}")


if __name__ == "__main__":
    sys.exit(main())
