"""Issue 4's recovery study: how close a fit started far from the truth came to it, and how
the thesis's own per-test procedures do on the same data from the same start.

Reads a ``fit.json`` written by ``kneeid fit FILE --start perturbed:SEED`` on virtual-rig data
with no hidden effect (the truth is then the thesis circuit the rig runs) and reports: the
A_eff error over the open, determined table entries (target 3 %), the friction and dead-volume
errors (target 10 %), and the held-out MAE per signal against the sensor noise floor
(sqrt(2/pi) sigma, sigma estimated from each held-out recording; target 1.2x).

With ``--classic`` the same figures for the classic baseline, built from the same start on the
same training tests: per-test flow-function fits to dP/dt (Table 4.2, extended column, cracking
ratio predetermined; ``kneeid.classic.classic_valve``) for the tables, the quasi-static
friction map (section 4.3.3) for the friction, and the start's dead volumes (the thesis tuned
them by hand; no procedure to reproduce). A Markdown table of both goes to ``--table``.

    kneeid fit data/default.h5 --out out/perturbed --start perturbed:1 --max-steps 30
    python experiments/perturbed_recovery.py out/perturbed/fit.json --classic --json out/recovery.json \\
        --table out/recovery.md
"""

import argparse
import json
import os
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from kneeid.batch import use_cpu_cores  # noqa: E402

use_cpu_cores()  # one host CPU device per core, before JAX starts its backend

from kneeid import read_recording, thesis_circuit  # noqa: E402
from kneeid.batch import measured  # noqa: E402
from kneeid.fit import fit_json, metrics, noise_level, perturb, simulate_tests  # noqa: E402
from kneeid.valve import PATHS  # noqa: E402


def recovery(doc: dict, rec, truth, undetermined: set) -> dict:
    """Recovery figures of one fit document (fit.json format) against the ``truth`` circuit."""
    out = {"tables": {}, "friction": {}, "dead_volumes": {}, "heldout": {}}
    errs = []
    for p in PATHS:
        fitted = np.asarray(doc["parameters"]["valve"]["tables"][p]["A_eff_m2"])
        true = np.asarray(getattr(truth.valve, p).A_eff)
        det = [k for k in np.flatnonzero(true > 0) if f"valve.{p}.A_eff[{k}]" not in undetermined]
        e = np.abs(fitted[det] / true[det] - 1.0)
        errs += list(e)
        out["tables"][p] = {"determined": len(det), "open": int(np.sum(true > 0)), "max_error": float(e.max()),
                            "median_error": float(np.median(e)), "within_3pct": float(np.mean(e <= 0.03))}
    out["tables"]["all"] = {"max_error": float(np.max(errs)), "median_error": float(np.median(errs)),
                            "within_3pct": float(np.mean(np.asarray(errs) <= 0.03)), "entries": len(errs)}
    fr = doc["parameters"]["friction"]
    for d in ("positive", "negative"):
        tb = getattr(truth.friction, d)
        for k, f in (("F_sf_N", "F_sf"), ("F_cf_N", "F_cf"), ("C_vf_Ns_m", "C_vf"), ("xdot_s_m_s", "xdot_s"),
                     ("delta", "delta")):
            out["friction"][f"{d}.{f}"] = fr[d][k] / float(getattr(tb, f)) - 1.0
    for k, f in (("V_0A_m3", "V_0A"), ("V_0B_m3", "V_0B")):
        out["dead_volumes"][f] = doc["parameters"]["cylinder"][k] / float(getattr(truth.cylinder, f)) - 1.0
    ratios, maes = {}, {}
    for tid in doc["split"]["heldout"]:
        m = doc["metrics"].get(tid)
        if not m:
            continue
        for name, y in measured(rec.tests[tid]).items():
            if name in m and m[name]["mae"] is not None:
                floor = np.sqrt(2 / np.pi) * noise_level(y)
                ratios.setdefault(name, []).append(m[name]["mae"] / floor)
                maes.setdefault(name, []).append(m[name]["mae"])
    out["heldout"] = {k: {"median_ratio": float(np.median(v)), "max_ratio": float(np.max(v)),
                          "median_mae": float(np.median(maes[k])), "tests": len(v)} for k, v in ratios.items()}
    return out


def classic_baseline(rec, start, train: list, log=print):
    """The classic circuit (see the module docstring) and its per-test orifice estimates."""
    from kneeid.classic import classic_valve, initial_friction_from_map

    c, rows = classic_valve(start, rec, [t for t in train if rec.tests[t].configuration == "vessel"], log=log)
    free = [t for t in train if rec.tests[t].configuration == "cylinder_free"]
    c, _ = initial_friction_from_map(c, rec, free, log=log)
    return c, rows


def _table(figs: dict) -> str:
    cols = list(figs)
    L = ["| figure (target) | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    row = lambda label, f: L.append(f"| {label} | " + " | ".join(f(figs[c]) for c in cols) + " |")
    row("A_eff entries within 3 % (all)", lambda g: f"{100 * g['tables']['all']['within_3pct']:.0f} % of {g['tables']['all']['entries']}")
    row("A_eff median / max error", lambda g: f"{100 * g['tables']['all']['median_error']:.2f} / {100 * g['tables']['all']['max_error']:.1f} %")
    row("friction max error (10 %)", lambda g: f"{100 * max(abs(v) for v in g['friction'].values()):.1f} %")
    row("friction errors > 10 %", lambda g: ", ".join(k for k, v in g["friction"].items() if abs(v) > 0.1) or "none")
    row("dead volumes V_0A / V_0B (10 %)", lambda g: " / ".join(f"{100 * v:+.1f} %" for v in g["dead_volumes"].values()))
    sigs = sorted({s for g in figs.values() for s in g["heldout"]})
    for s in sigs:
        row(f"held-out {s} MAE / floor, median (max) (1.2x)",
            lambda g, s=s: f"{g['heldout'][s]['median_ratio']:.2f} ({g['heldout'][s]['max_ratio']:.2f})" if s in g["heldout"] else "-")
    return "\n".join(L) + "\n"


def _write(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit_json")
    ap.add_argument("--classic", action="store_true", help="also build and score the classic per-test baseline")
    ap.add_argument("--start", default=None, help="start of the fit (default: as recorded in fit.json)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--table", default=None, help="Markdown table of the figures")
    a = ap.parse_args()
    doc = json.loads(Path(a.fit_json).read_text())
    rec = read_recording(doc["recording"])
    truth = thesis_circuit(doc["model"]["flow_function"], doc["model"]["discharge_coefficient"])
    # An entry counts as determined if any stage that trained it could determine it.
    trained, determined = set(), set()
    for st in doc["optimizer"]["stages"]:
        names = set(st.get("standard_errors", {}))
        trained |= names
        determined |= names - set(st.get("undetermined", []))
    undetermined = trained - determined
    figs = {"joint fit (kneeid)": recovery(doc, rec, truth, undetermined)}
    if a.classic:
        start_s = a.start or doc["optimizer"].get("start")
        if not start_s or not start_s.startswith("perturbed"):
            sys.exit(f"{a.fit_json}: the fit's start is not recorded as perturbed:SEED; give --start")
        start = perturb(truth, int(start_s.split(":")[1]) if ":" in start_s else 0)
        train, held = doc["split"]["train"], doc["split"]["heldout"]
        classic, rows = classic_baseline(rec, start, train)
        print(f"classic: {len(rows)} per-test orifice fits; simulating {len(held)} held-out tests", flush=True)
        m = metrics(rec, simulate_tests(classic, rec, held))
        cdoc = fit_json(rec, classic, [], m, set())
        cdoc["split"] = {"train": train, "heldout": held}
        figs["classic per-test (thesis)"] = recovery(cdoc, rec, truth, undetermined)
        figs["classic per-test (thesis)"]["orifice_fits"] = rows
    if a.classic:
        worst = sorted(((m[t]["p_vessel"]["mae"], t) for t in held if "p_vessel" in m.get(t, {})), reverse=True)[:3]
        print("classic, worst held-out p_vessel MAE (Pa):", ", ".join(f"{t} {v:.0f}" for v, t in worst))
    if a.json:
        _write(Path(a.json), json.dumps(figs, indent=1))
    if a.table:
        _write(Path(a.table), f"# Recovery from {doc['optimizer'].get('start', a.start)} on {doc['recording']}\n\n" + _table(figs))
    print(_table(figs))


if __name__ == "__main__":
    main()
