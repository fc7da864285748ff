"""Fault injection: a directory of bad (and good) input files, each with the command-line
call that must handle it and what handling correctly means.

Each bad recording breaks one rule of ``docs/spec/recording-format.md`` (or is truncated,
corrupted or missing); bad CSV / LabVIEW logs break an importer's contract. Handled correctly
means: exit status 2 for a bad file and 0 for a good one, one line on stderr naming the file
(and the test and field where the rule has them), no traceback, and the input file unchanged.
:func:`run_suite` runs every case and counts; ``experiments/fault_injection.py`` is its
command-line front end and ``tests/test_faults.py`` runs it in CI.
"""

import contextlib
import dataclasses
import hashlib
import io
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from .recording import Recording, Test, write_recording


def good_recording() -> Recording:
    """A small valid recording: one vessel test and one free-rod test, 1 s at 1 kHz."""
    t = np.arange(0, 1.0, 1e-3)
    tests = {
        "v1": Test("v1", {"kind": "orifice_charge", "configuration": "vessel", "channel": "A",
                          "signal": {"type": "square", "amplitude": 3.0, "offset": 3.0, "frequency": 0.2, "duty": 0.7},
                          "sample_rate_hz": 1000.0, "control_rate_hz": 100.0, "cycles": 1, "vessel_volume_m3": 4e-4,
                          "averaged": False},
                   {"t": t, "u": np.full_like(t, 6.0), "p_supply": np.full_like(t, 7e5),
                    "p_vessel": np.linspace(1e5, 6e5, len(t)), "extra_temperature": np.full_like(t, 293.0)}),
        "c1": Test("c1", {"kind": "free_rod", "configuration": "cylinder_free", "channel": "A",
                          "signal": {"type": "sine", "amplitude": 0.6, "offset": 5.1, "frequency": 2.0},
                          "sample_rate_hz": 1000.0, "control_rate_hz": 100.0},
                   {"t": t, "u": 5.1 + 0.6 * np.sin(4 * np.pi * t), "p_supply": np.full_like(t, 7e5),
                    "p_A": np.full_like(t, 4e5), "p_B": np.full_like(t, 4.5e5), "x": 0.005 * np.sin(4 * np.pi * t)}),
    }
    return Recording(tests=tests, provenance="synthetic: kneeid.faults.good_recording")


def _replace(name, data, units=None):
    def fn(f):
        grp = f[str(Path(name).parent)]
        leaf = Path(name).name
        old_units = grp[leaf].attrs.get("units")
        del grp[leaf]
        grp.create_dataset(leaf, data=data)
        if (units or old_units) is not None:
            grp[leaf].attrs["units"] = units or old_units
    return fn


#: One mutation of the good recording per rule: name -> (mutation of the open h5py file,
#: words the error message must contain).
HDF5_FAULTS = {
    "missing format": (lambda f: f.attrs.__delitem__("format"), ["format"]),
    "unknown format": (lambda f: f.attrs.__setitem__("format", "other"), ["format"]),
    "newer version": (lambda f: f.attrs.__setitem__("format_version", 2), ["format_version", "newer"]),
    "bad version": (lambda f: f.attrs.__setitem__("format_version", "one"), ["format_version"]),
    "no tests group": (lambda f: f.__delitem__("tests"), ["tests"]),
    "missing dataset": (lambda f: f["tests/v1"].__delitem__("p_vessel"), ["'v1'", "'p_vessel'", "missing"]),
    "missing attribute": (lambda f: f["tests/v1"].attrs.__delitem__("kind"), ["'v1'", "'kind'"]),
    "unequal lengths": (_replace("tests/c1/x", np.zeros(10)), ["'c1'", "'x'", "length"]),
    "2-D dataset": (_replace("tests/c1/p_A", np.full((1000, 2), 4e5)), ["'c1'", "'p_A'", "1-D"]),
    "non-monotonic time": (lambda f: f["tests/v1/t"].__setitem__(5, 0.0), ["'v1'", "'t'", "strictly increasing"]),
    "NaN sample": (lambda f: f["tests/c1/p_A"].__setitem__(7, np.nan), ["'c1'", "'p_A'", "NaN"]),
    "gauge pressure": (lambda f: f["tests/v1/p_vessel"].__setitem__(slice(None), np.linspace(0, 5e5, 1000)),
                       ["'v1'", "'p_vessel'", "absolute"]),
    "gauge pressure in kPa": (lambda f: f["tests/v1/p_vessel"].__setitem__(slice(None), np.linspace(0, 500, 1000)),
                              ["'v1'", "'p_vessel'", "absolute"]),
    "pressure in bar": (lambda f: f["tests/c1/p_B"].__setitem__(slice(None), 4.5), ["'c1'", "'p_B'", "absolute"]),
    "position in mm": (lambda f: f["tests/c1/x"].__setitem__(slice(None), 5.0 * np.sin(np.arange(1000))),
                       ["'c1'", "'x'", "stroke"]),
    "command out of range": (lambda f: f["tests/v1/u"].__setitem__(3, 10.5), ["'v1'", "'u'", "0..10 V"]),
    "command in mV": (lambda f: f["tests/v1/u"].__setitem__(slice(None), 6000.0), ["'v1'", "'u'", "0..10 V"]),
    "wrong units": (lambda f: f["tests/v1/p_vessel"].attrs.__setitem__("units", "kPa"), ["'v1'", "'p_vessel'", "units"]),
    "missing units": (lambda f: f["tests/v1/p_supply"].attrs.__delitem__("units"), ["'v1'", "'p_supply'", "units"]),
    "bad configuration": (lambda f: f["tests/v1"].attrs.__setitem__("configuration", "tank"), ["'v1'", "'configuration'"]),
    "bad channel": (lambda f: f["tests/v1"].attrs.__setitem__("channel", "C"), ["'v1'", "'channel'"]),
    "no vessel volume": (lambda f: f["tests/v1"].attrs.__delitem__("vessel_volume_m3"), ["'v1'", "'vessel_volume_m3'"]),
    "negative sample rate": (lambda f: f["tests/v1"].attrs.__setitem__("sample_rate_hz", -1.0), ["'v1'", "'sample_rate_hz'"]),
    "bad test id": (lambda f: f.move("tests/v1", "tests/v 1"), ["test id"]),
    "bad signal JSON": (lambda f: f["tests/v1"].attrs.__setitem__("signal", "{not json"), ["'v1'", "'signal'"]),
}


@dataclasses.dataclass
class Case:
    """One fault-injection case: the CLI arguments, the input files that must stay unchanged,
    the expected exit status and words the error line must contain."""

    name: str
    argv: list
    inputs: list
    status: int
    words: list = dataclasses.field(default_factory=list)


def _csv(path: Path, header: str, rows: np.ndarray) -> Path:
    path.write_text(header + "\n" + "\n".join(",".join(f"{v:.9g}" for v in r) for r in rows) + "\n")
    return path


def build_suite(directory) -> list[Case]:
    """Write the bad and good files into ``directory`` (created) and return the cases."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    cases = []
    good = write_recording(good_recording(), d / "good.h5")
    cases.append(Case("good recording", ["info", str(good)], [good], 0))
    for name, (fn, words) in HDF5_FAULTS.items():
        path = write_recording(good_recording(), d / (name.replace(" ", "_") + ".h5"))
        with h5py.File(path, "r+") as f:
            fn(f)
        cases.append(Case(name, ["info", str(path)], [path], 2, [str(path), *words]))
    data = good.read_bytes()
    trunc = d / "truncated.h5"
    trunc.write_bytes(data[: len(data) // 3])
    cases.append(Case("truncated HDF5", ["info", str(trunc)], [trunc], 2, [str(trunc), "HDF5"]))
    junk = d / "corrupted.h5"
    junk.write_bytes(b"\x89HDF\r\n" + bytes(range(256)) * 8)
    cases.append(Case("corrupted HDF5", ["info", str(junk)], [junk], 2, [str(junk), "HDF5"]))
    missing = d / "missing.h5"
    cases.append(Case("missing file", ["info", str(missing)], [], 2, [str(missing), "not found"]))
    # The fitting and simulating commands refuse bad files the same way (before any work).
    bad_fit = d / "gauge_pressure.h5"
    cases.append(Case("fit on a gauge-pressure file", ["fit", str(bad_fit), "--out", str(d / "fit_out")], [bad_fit], 2,
                      [str(bad_fit), "'p_vessel'", "absolute"]))
    cases.append(Case("simulate on a NaN file", ["simulate", str(d / "NaN_sample.h5"), "--out", str(d / "sim_out")],
                      [d / "NaN_sample.h5"], 2, ["NaN", "'p_A'"]))
    cases.append(Case("output exists", ["generate", "--out", str(good), "--protocols", "orifice_A_charge_8p0"], [good], 2,
                      [str(good), "exists"]))
    cases.append(Case("unknown test id", ["fit", str(good), "--out", str(d / "fit_out2"), "--tests", "nope"], [good], 2,
                      ["unknown tests", "nope"]))

    # CSV importer.
    t = np.arange(0.0, 1.0, 1e-3)
    rows = np.column_stack([t, np.full_like(t, 6.0), np.full_like(t, 600.0), np.linspace(0.0, 500.0, len(t))])
    attrs = d / "vessel_attrs.json"
    attrs.write_text(json.dumps({"test_id": "csv_vessel", "kind": "orifice_charge", "configuration": "vessel",
                                 "channel": "A", "vessel_volume_m3": 4e-4, "sample_rate_hz": 1000.0,
                                 "control_rate_hz": 100.0, "signal": {"type": "constant", "value": 6.0}}))
    ok = _csv(d / "gauge_kPa_declared.csv", "t[s],u[V],p_supply[kPa_g],p_vessel[kPa_g]", rows)
    cases.append(Case("CSV with declared gauge kPa", ["import", "csv", str(ok), "--attrs", str(attrs),
                                                      "--out", str(d / "csv_ok.h5")], [ok, attrs], 0))
    bad = _csv(d / "gauge_kPa_as_absolute.csv", "t[s],u[V],p_supply[kPa],p_vessel[kPa]", rows)
    cases.append(Case("CSV gauge kPa declared absolute", ["import", "csv", str(bad), "--attrs", str(attrs),
                                                          "--out", str(d / "csv_bad.h5")], [bad, attrs], 2,
                      [str(bad), "'csv_vessel'", "'p_vessel'", "absolute"]))
    broken = d / "attrs_broken.json"
    broken.write_text('{"kind": "orifice_charge",')
    cases.append(Case("attributes not JSON", ["import", "csv", str(ok), "--attrs", str(broken),
                                              "--out", str(d / "csv_attrs.h5")], [ok, broken], 2, [str(broken), "JSON"]))
    noattr = d / "attrs_incomplete.json"
    noattr.write_text(json.dumps({"configuration": "vessel"}))
    cases.append(Case("attributes incomplete", ["import", "csv", str(ok), "--attrs", str(noattr),
                                                "--out", str(d / "csv_attrs2.h5")], [ok, noattr], 2,
                      [str(ok), "'kind'", "missing"]))
    unit = _csv(d / "unknown_unit.csv", "t[s],u[V],p_supply[psi],p_vessel[kPa_g]", rows)
    cases.append(Case("CSV unknown unit", ["import", "csv", str(unit), "--attrs", str(attrs),
                                           "--out", str(d / "csv_unit.h5")], [unit, attrs], 2,
                      [str(unit), "p_supply", "psi"]))
    text = d / "not_numeric.csv"
    text.write_text("t[s],u[V],p_supply[kPa_g],p_vessel[kPa_g]\n0,6,600,abc\n")
    cases.append(Case("CSV not numeric", ["import", "csv", str(text), "--attrs", str(attrs),
                                          "--out", str(d / "csv_text.h5")], [text, attrs], 2, [str(text), "numeric"]))
    back = _csv(d / "time_backwards.csv", "t[s],u[V],p_supply[kPa_g],p_vessel[kPa_g]", rows[::-1])
    cases.append(Case("CSV time backwards", ["import", "csv", str(back), "--attrs", str(attrs),
                                             "--out", str(d / "csv_back.h5")], [back, attrs], 2,
                      [str(back), "'csv_vessel'", "'t'", "increasing"]))
    # LabVIEW importer: a column the calibration does not cover.
    log = d / "labview.txt"
    log.write_text("t\tu\tp\n" + "\n".join(f"{a:.4f}\t6.0\t{b:.4f}" for a, b in zip(t, np.linspace(0, 5, len(t)))))
    cal = d / "calibration.toml"
    cal.write_text('[columns]\norder = ["t", "u", "p_vessel"]\nskip_rows = 1\n[sensors.p_A]\ngain = 1e5\ngauge = true\n')
    cases.append(Case("LabVIEW column without calibration", ["import", "labview", str(log), "--calibration", str(cal),
                                                             "--attrs", str(attrs), "--out", str(d / "lv.h5")],
                      [log, cal, attrs], 2, [str(cal), "p_vessel", "calibration"]))
    return cases


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run_case(case: Case, in_process: bool = True) -> tuple[bool, str]:
    """Run one case; returns (handled correctly, why not / the error line)."""
    before = {p: _digest(p) for p in case.inputs}
    if in_process:
        from .cli import main

        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                status = main(case.argv)
        except BaseException as e:  # noqa: BLE001 - an escaping exception is exactly the failure counted
            return False, f"raised {type(e).__name__}: {e}"
        stderr = err.getvalue()
    else:
        p = subprocess.run([sys.executable, "-m", "kneeid.cli", *case.argv], capture_output=True, text=True,
                           timeout=600)
        status, stderr = p.returncode, p.stderr
    changed = [str(p) for p in case.inputs if _digest(p) != before[p]]
    if changed:
        return False, f"input modified: {changed}"
    if status != case.status:
        return False, f"exit status {status}, expected {case.status}: {stderr.strip()[-300:]}"
    if "Traceback" in stderr:
        return False, "printed a traceback"
    if case.status != 0:
        lines = [ln for ln in stderr.splitlines() if ln.strip()]
        if len(lines) != 1:
            return False, f"{len(lines)} lines on stderr, expected 1: {stderr[-300:]}"
        missing = [w for w in case.words if w not in lines[0]]
        if missing:
            return False, f"message lacks {missing}: {lines[0]}"
        return True, lines[0]
    return True, "ok"


def run_suite(directory, in_process: bool = True, log=print) -> dict:
    """Build the suite in ``directory``, run every case, log one line per case and return
    {"cases": n, "handled": k, "results": [...]}."""
    cases = build_suite(directory)
    results = []
    for c in cases:
        ok, why = run_case(c, in_process)
        results.append({"case": c.name, "argv": c.argv, "expected_status": c.status, "handled": ok, "detail": why})
        log(f"{'ok  ' if ok else 'FAIL'} {c.name:38s} {why[:150]}")
    handled = sum(r["handled"] for r in results)
    log(f"handled correctly: {handled}/{len(results)}")
    return {"cases": len(results), "handled": handled, "results": results}
