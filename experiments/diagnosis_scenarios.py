"""Diagnosis scenario suite (issue 6): virtual-rig recordings that each conceal one effect (a few
conceal two, some none), diagnosed by ``kneeid.diagnose`` with no knowledge of the truth.

    python experiments/diagnosis_scenarios.py --set dev [--out out/scenarios] [--only NAME ...]
    python experiments/diagnosis_scenarios.py --set heldback      # run last, once

Each scenario: the rig's truth (effect, magnitude, seed), the diagnosis protocol set
(:func:`kneeid.protocols.diagnosis_protocols`, 200 Hz), then the diagnosis. Per scenario the
table gives the top-ranked and the accepted effects, held-out MAE before/after on the most
improved signal, the fraction of the gap to the noise floor closed (noise MAE = 0.80 sigma,
sigma estimated from the data), the held-out test and signal the conclusion made worst (its
MAE after / before: the gap reads one signal only), and the recovered magnitude against the
truth where the candidate's parameter has a counterpart in the rig's truth model. Results are appended to
``summary.json`` / ``summary.md`` after every scenario (a rerun skips finished ones).

The ``heldback`` set uses other seeds and magnitudes than ``dev`` and was not looked at while
the diagnosis was developed. The ``foreign`` set's rigs are built on another of the thesis's
orifice models (ISO 6358, the theoretical function, Pugi's Cd; ``FOREIGN``).
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from kneeid.batch import use_cpu_cores  # noqa: E402

use_cpu_cores()  # one host CPU device per core, before JAX starts its backend

from kneeid.circuit import thesis_circuit  # noqa: E402
from kneeid.diagnose import diagnose  # noqa: E402
from kneeid.fit import noise_level  # noqa: E402
from kneeid.protocols import diagnosis_protocols  # noqa: E402
from kneeid.recording import read_recording, write_recording  # noqa: E402
from kneeid.rig import EFFECTS, VirtualRig  # noqa: E402

#: (scenario name, {effect: overrides}, seed). Magnitudes are a fraction of the rig's defaults,
#: chosen so that the nominal fit's error is of the order of the noise floor.
DEV = [
    ("null_a", {}, 201),
    ("pressure_dependent_friction", {"pressure_dependent_friction": {"kappa": 0.15}}, 202),
    # 0.04 V left the nominal fit at 2L/n = 58 (session 4), far beyond the issue's ~2x noise;
    # the excess scales with the offset squared, so 0.01 V.
    ("valve_null_offset", {"valve_null_offset": {"offset_V": 0.01}}, 203),
    ("valve_spool_dynamics", {"valve_spool_dynamics": {"f_n_hz": 25.0, "zeta": 0.8}}, 204),
    ("sensor_delay", {"sensor_delay": {"signal": "p_A", "delay_s": 0.004}}, 205),
    ("frictional_lag", {"frictional_lag": {"tau_s": 0.02}}, 206),
    ("presliding", {"presliding": {}}, 207),
    ("position_dependent_friction", {"position_dependent_friction": {"bump": 0.2, "slope": 0.05}}, 208),
    ("valve_leakage", {"valve_leakage": {"G_kg_s_Pa": 0.6e-11}}, 209),
    ("piston_leakage", {"piston_leakage": {"G_AB_kg_s_Pa": 0.8e-11, "G_rod_kg_s_Pa": 0.15e-11}}, 210),
    ("tube_dynamics", {"tube_dynamics": {"length_m": 1.5}}, 211),
    ("supply_pressure_droop", {"supply_pressure_droop": {"A_s_m2": 2.5e-5}}, 212),
    ("heat_transfer", {"heat_transfer": {"tau_th_s": 1.0}}, 213),
    ("null_b", {}, 214),
    ("pair_lag_pressure", {"frictional_lag": {"tau_s": 0.02}, "pressure_dependent_friction": {"kappa": 0.15}}, 215),
    # At 0.01 V and 4 ms the nominal fit's held-out MAE on the most affected signal was 8.0x
    # and 8.7x the noise MAE (session 23), beyond the "at most about twice". The
    # misfit is linear in either magnitude to first order and adds to the noise as
    # sqrt(n^2 + m^2), so a ratio of 2 needs the magnitude times sqrt(3) / sqrt(r^2 - 1):
    # 0.22 and 0.20 of those.
    ("valve_null_offset_small", {"valve_null_offset": {"offset_V": 0.0022}}, 216),
    ("sensor_delay_small", {"sensor_delay": {"signal": "p_A", "delay_s": 0.0008}}, 217),
    # The same rule: frictional lag's 20 ms left 6.25x (0.28 of it), the spool's 25 Hz
    # (equivalent delay 2 zeta / omega_n = 10.2 ms) a nominal loss of 179 212, 2L/n = 74
    # (0.20 of the delay: 2.0 ms, 125 Hz at zeta 0.8).
    ("frictional_lag_small", {"frictional_lag": {"tau_s": 0.0056}}, 218),
    ("valve_spool_dynamics_small", {"valve_spool_dynamics": {"f_n_hz": 125.0, "zeta": 0.8}}, 219),
    # The 2.5e-5 m^2 restriction left the nominal fit at 1.11x the noise MAE (session 25): the
    # valve tables absorb the droop. The droop's pressure drop goes as 1 / A_s^2: 6x at 1e-5.
    ("supply_pressure_droop_large", {"supply_pressure_droop": {"A_s_m2": 1.0e-5}}, 220),
]
RATE_HZ = 200.0  # the recordings' output rate (block averages of the rig's 1 kHz capture)
HELDBACK = [
    ("hb_null", {}, 901),
    ("hb_pressure_dependent_friction", {"pressure_dependent_friction": {"kappa": 0.2}}, 902),
    ("hb_valve_null_offset", {"valve_null_offset": {"offset_V": -0.012}}, 903),
    ("hb_sensor_delay", {"sensor_delay": {"signal": "x", "delay_s": 0.005}}, 904),
    ("hb_frictional_lag", {"frictional_lag": {"tau_s": 0.03}}, 905),
    ("hb_valve_leakage", {"valve_leakage": {"G_kg_s_Pa": 0.9e-11}}, 906),
    ("hb_spool", {"valve_spool_dynamics": {"f_n_hz": 20.0, "zeta": 0.7}}, 907),
    ("hb_pair_offset_delay", {"valve_null_offset": {"offset_V": 0.012}, "sensor_delay": {"signal": "p_B", "delay_s": 0.005}}, 908),
    # Sized by the rule of the small dev ones (session 23), before any held-back run.
    ("hb_valve_null_offset_small", {"valve_null_offset": {"offset_V": -0.0025}}, 909),
    ("hb_sensor_delay_small", {"sensor_delay": {"signal": "p_B", "delay_s": 0.001}}, 910),
    ("hb_frictional_lag_small", {"frictional_lag": {"tau_s": 0.007}}, 911),
    ("hb_spool_small", {"valve_spool_dynamics": {"f_n_hz": 110.0, "zeta": 0.7}}, 912),
    # Added in session 31 with the RC droop candidate, before any run: the droop's sag goes as
    # 1 / A_s^2 (0.69x the dev 1e-5 m^2's), and a larger inlet volume than the dev's.
    ("hb_supply_pressure_droop", {"supply_pressure_droop": {"A_s_m2": 1.2e-5, "V_s_m3": 8e-5}}, 913),
    # Added in session 40, before any diagnosis of them: effects no held-back scenario had
    # concealed, sized by experiments/size_scenarios.py (the nominal fit alone, seed 950) so
    # that the effect's own misfit is sqrt(3) noise MAEs on the signal it shows on most (the
    # rule of the small dev ones). At its dev 1.5 m the tube left the vessel tests' p_vessel at
    # 292x the noise, and the rule's 9 mm is no tube: not added.
    ("hb_piston_leakage", {"piston_leakage": {"G_AB_kg_s_Pa": 5.2e-12, "G_rod_kg_s_Pa": 9.7e-13}}, 914),
    ("hb_position_dependent_friction", {"position_dependent_friction": {"bump": 0.043, "slope": 0.011}}, 915),
    ("hb_presliding", {"presliding": {"k_N_m": [3.3e5, 1.25e5, 4.2e4]}}, 916),
    ("hb_valve_leakage_small", {"valve_leakage": {"G_kg_s_Pa": 5.7e-12}}, 918),
    # Added in session 44, before any run of them: seeds no run had used, two more clean rigs
    # (the held-back set had one null), and magnitudes between the dev and held-back ones'.
    ("hb2_null_a", {}, 941),
    ("hb2_null_b", {}, 942),
    ("hb2_frictional_lag", {"frictional_lag": {"tau_s": 0.01}}, 943),
    ("hb2_pressure_dependent_friction", {"pressure_dependent_friction": {"kappa": 0.1}}, 944),
    ("hb2_valve_null_offset", {"valve_null_offset": {"offset_V": 0.004}}, 945),
    ("hb2_sensor_delay", {"sensor_delay": {"signal": "p_A", "delay_s": 0.002}}, 946),
]

#: Rigs built on another of the thesis's orifice models than kneeid's own (its appendix I
#: tables for that model), each with a fourth entry naming it: the diagnosis must choose that
#: model's form (kneeid.compare.select_flow_model) and then find the effect as on its own rig.
#: Added in session 48 with the choice, before any run of them; seeds no run had used,
#: magnitudes those of the hb2 scenarios.
FOREIGN = [
    ("fr_iso_null", {}, 961, "iso1989/constant"),
    ("fr_iso_frictional_lag", {"frictional_lag": {"tau_s": 0.01}}, 962, "iso1989/constant"),
    ("fr_theoretical_pugi_null", {}, 963, "theoretical/pugi"),
    ("fr_theoretical_pugi_pressure_dependent_friction", {"pressure_dependent_friction": {"kappa": 0.1}}, 964,
     "theoretical/pugi"),
    ("fr_iso_pugi_valve_null_offset", {"valve_null_offset": {"offset_V": 0.004}}, 965, "iso1989/pugi"),
    ("fr_theoretical_sensor_delay", {"sensor_delay": {"signal": "p_A", "delay_s": 0.002}}, 966, "theoretical/constant"),
]


def gap_to_floor(imp: dict, sigma_true: float, sigma_estimated: float) -> dict:
    """Fraction of the gap to the noise floor closed on held-out tests. The floor is the MAE
    of white noise of the rig's known std (sqrt(2 / pi) sigma): the data's own estimate
    (:func:`kneeid.fit.noise_level`, MAD of second differences) reads high where a signal
    has fast genuine detail, as the fixed rod's force does at the 100 Hz command steps, and a
    high floor overstates the gap closed (over 100 % in session 24)."""
    b, f = imp["heldout_mae_before"], imp["heldout_mae_after"]
    floor = np.sqrt(2.0 / np.pi) * sigma_true
    return {"noise_mae": floor, "noise_mae_estimated": np.sqrt(2.0 / np.pi) * sigma_estimated,
            "gap_closed": (b - f) / (b - floor) if b > floor else None, "nominal_over_noise": b / floor}


def heldout_worst(report: dict):
    """The held-out (test, signal) whose MAE the conclusion changed most for the worse:
    ``{"test", "signal", "before", "after", "ratio"}`` with ratio = after / before, the largest
    over every held-out test and signal (below 1 where all improved); None where the report
    has no after-model. The gap column reads one signal only, which hides a test made worse."""
    after = (report.get("after") or {}).get("metrics")
    if not after:
        return None
    before = report["baseline"]["metrics"]
    rows = [{"test": t, "signal": sig, "before": before[t][sig]["mae"], "after": after[t][sig]["mae"]}
            for t in report["split"]["heldout"] if t in after and t in before
            for sig in after[t] if sig in before[t] and before[t][sig]["mae"] > 0]
    if not rows:
        return None
    w = max(rows, key=lambda r: r["after"] / r["before"])
    return w | {"ratio": w["after"] / w["before"]}


def recovered_vs_truth(effects: dict, finding: dict):
    """(truth, recovered) of the top finding's magnitude where the candidate's parameter has a
    counterpart in the rig's truth model, else None."""
    name = finding["effect"]
    if name not in effects:
        return None
    truth = {**EFFECTS[name]["defaults"], **effects[name]}
    p = finding.get("parameters", {})
    if not p:
        return None
    if name == "pressure_dependent_friction":
        return truth["kappa"], float(np.mean(p["kappa"]))     # symmetric (p/5 bar)^0.8 vs linear, per direction
    if name == "valve_null_offset":
        return truth["offset_V"], p["offset_V"]
    if name == "valve_leakage":
        return truth["G_kg_s_Pa"], p["G_kg_s_Pa"]
    if name == "piston_leakage":
        return truth["G_AB_kg_s_Pa"], p["G_AB_kg_s_Pa"]
    if name == "frictional_lag":                           # critically damped pair of tau: equivalent delay 2 tau
        return 2 * truth["tau_s"], p["tau_s"]
    if name == "valve_spool_dynamics":                      # 2nd-order lag: equivalent delay 2 zeta / omega_n
        return 2 * truth["zeta"] / (2 * np.pi * truth["f_n_hz"]), p["tau_s"]
    if name == "sensor_delay":
        k = ("p_vessel", "p_A", "p_B", "x", "F").index(truth["signal"])
        return truth["delay_s"], p["delay_s"][k]
    if name == "presliding":                               # initial stiffness: sum k_i (the w_i sum to 1) vs phi k
        return float(np.sum(truth["k_N_m"])), p["phi"] * p["k_N_m"]
    if name == "heat_transfer":
        return 1.0 / truth["tau_th_s"], p["h_1_s"]
    if name == "supply_pressure_droop" and "A_s_m2" in finding.get("derived", {}):
        return truth["A_s_m2"], finding["derived"]["A_s_m2"]  # the turbulent part's orifice
    return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", choices=["dev", "heldback", "foreign"], default="dev")
    ap.add_argument("--out", default="out/scenarios")
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--max-steps", type=int, default=20)
    ap.add_argument("--candidate-steps", type=int, default=6)
    # As kneeid diagnose's default: with 2, a held-back piston leakage ranked third (z 1.0, behind
    # two candidates fitted and rejected) was never fitted; fitted, it was accepted (session 42).
    ap.add_argument("--top", type=int, default=3, help="candidates fitted after the ranking (kneeid diagnose --top)")
    ap.add_argument("--refloor", action="store_true",
                    help="recompute the noise floor, gap and worst held-out columns of the rows already "
                         "in the summary (rows written before those columns were)")
    a = ap.parse_args()
    scen = {"dev": DEV, "heldback": HELDBACK, "foreign": FOREIGN}[a.set]
    if a.only:
        scen = [s for s in scen if s[0] in a.only]
    out = Path(a.out) / a.set
    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "summary.json"
    summary = _load_summary(summary_path)
    if a.refloor:
        _refloor(summary, out)
        _write_summary(summary, summary_path)
    mine = {}  # the rows this run wrote
    for name, effects, seed, *rig_model in scen:
        if name in summary:
            print(f"{name}: done earlier ({summary[name]['conclusion']})")
            continue
        t0 = time.time()
        rec_path = out / f"{name}.h5"
        if not rec_path.exists():
            rig = (VirtualRig(effects=effects, seed=seed) if not rig_model else
                   VirtualRig(effects=effects, seed=seed, circuit=thesis_circuit(*rig_model[0].split("/")),
                              circuit_label=f"thesis model with the {rig_model[0]} orifice model (appendix I)"))
            rec = rig.record(diagnosis_protocols(), output_rate_hz=RATE_HZ)
            write_recording(rec, rec_path)
        rec = read_recording(rec_path)
        rep = diagnose(rec, out / name, max_steps=a.max_steps, candidate_steps=a.candidate_steps, top=a.top,
                       log=lambda s: print(f"[{name}] {s}", flush=True))
        top = next(f for f in rep["findings"] if f["rank"] == 1)
        order = rep["conclusion"].split("+")  # strongest first
        acc = sorted((f for f in rep["findings"] if f["accepted"] and f["effect"] != "none"),
                     key=lambda f: order.index(f["effect"]) if f["effect"] in order else len(order))
        imp = (acc[0] if acc else top).get("improvement", {})
        # Top-1: the effect the diagnosis names (the first of its conclusion), "none" where it
        # names none; the best-scored candidate is reported beside it and not counted.
        named = acc[0]["effect"] if acc else "none"
        row = {"effects": effects, "seed": seed, "top1": named, "top1_by_score": top["effect"],
               "rig_orifice_model": rig_model[0] if rig_model else "extended/constant",
               "orifice_model": rep["baseline"]["orifice_model"],
               "conclusion": rep["conclusion"],
               "truth": "+".join(sorted(effects)) or "none", "seconds": time.time() - t0, "improvement": imp}
        if imp:
            row |= _floor_columns(row, rec)
        rv = recovered_vs_truth(effects, acc[0] if acc else top)
        row["magnitude_truth_recovered"] = rv
        row["heldout_worst"] = heldout_worst(rep)
        if (acc[0] if acc else top).get("derived"):
            row["derived"] = (acc[0] if acc else top)["derived"]
        # This run's rows merged into the file as it is now: another run into the same folder
        # may have added or rewritten rows since this one started (two runs each wrote back
        # only their own start).
        mine[name] = row
        summary = _load_summary(summary_path) | mine
        _write_summary(summary, summary_path)
        print(f"{name}: truth {row['truth']}, top-1 {row['top1']}, conclusion {row['conclusion']} "
              f"({row['seconds']:.0f} s)", flush=True)
    print(_table(summary))


def _floor_columns(row: dict, rec) -> dict:
    """The floor and gap columns of a row (its improvement's signal, in its recording)."""
    imp = row["improvement"]
    sig = imp["signal"]
    est = float(np.median([noise_level(t.data[sig]) for t in rec.tests.values() if sig in t.data]))
    return gap_to_floor(imp, VirtualRig(effects=row["effects"], seed=row["seed"]).noise_std(sig, RATE_HZ), est)


def _refloor(summary: dict, out: Path):
    """Rewrite the floor columns of every row from its stored held-out MAEs, and its worst
    held-out change from its report, in place."""
    for name, row in summary.items():
        if row.get("improvement"):
            row |= _floor_columns(row, read_recording(out / f"{name}.h5"))
        report = out / name / "report.json"
        if report.exists():
            row["heldout_worst"] = heldout_worst(json.loads(report.read_text()))


def _write_summary(summary: dict, path: Path):
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(summary, indent=1, default=float))
    tmp.replace(path)
    path.with_name("summary.md").write_text(_table(summary))


def _load_summary(path: Path) -> dict:
    """The rows of ``summary.json`` so far (none if absent). Rows written before top-1 was
    what the diagnosis names get that top-1 from their conclusion."""
    summary = json.loads(path.read_text()) if path.exists() else {}
    for r in summary.values():
        r["top1"] = r["conclusion"].split("+")[0]
    return summary


def _table(summary):
    lines = ["| scenario | truth | top-1 (named) | best score | conclusion | held-out MAE before -> after "
             "| nominal / noise MAE | gap closed | worst held-out after / before | magnitude truth / recovered "
             "| seconds |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in summary.items():
        imp = r.get("improvement") or {}
        mae = (f"{imp['signal']} {imp['heldout_mae_before']:.4g} -> {imp['heldout_mae_after']:.4g}" if imp else "")
        gap = f"{100 * r['gap_closed']:.0f} %" if r.get("gap_closed") is not None else ""
        mv = r.get("magnitude_truth_recovered")
        mv = f"{mv[0]:.3g} / {mv[1]:.3g}" if mv else ""
        ratio = f"{r['nominal_over_noise']:.2f}" if r.get("nominal_over_noise") is not None else ""
        w = r.get("heldout_worst")
        worst = f"{w['test']} {w['signal']} {w['before']:.4g} -> {w['after']:.4g} ({w['ratio']:.2f})" if w else ""
        lines.append(f"| {name} | {r['truth']} | {r['top1']} | {r.get('top1_by_score', r['top1'])} | {r['conclusion']} "
                     f"| {mae} | {ratio} | {gap} | {worst} | {mv} | {r['seconds']:.0f} |")
    ok1 = sum(1 for r in summary.values() if r["truth"] != "none" and r["top1"] in r["truth"].split("+"))
    n1 = sum(1 for r in summary.values() if r["truth"] != "none")
    nulls = [r for r in summary.values() if r["truth"] == "none"]
    lines += ["", f"top-1 right: {ok1}/{n1}; null scenarios with an accepted effect: "
                  f"{sum(1 for r in nulls if r['conclusion'] != 'none')}/{len(nulls)}"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
