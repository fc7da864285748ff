"""Importers: real seal-friction recordings (Zillen et al. 2021), LabVIEW logs, CSV."""

import json

import numpy as np
import pytest

from kneeid.gas import P_ATM
from kneeid.importers import ZILLEN_PISTON_AREA, import_csv, import_labview, import_zillen
from kneeid.recording import RecordingError, read_recording, write_recording

from .conftest import REAL_DATA

needs_real = pytest.mark.skipif(not REAL_DATA.is_dir(), reason="../shared/real-data not present")


@needs_real
def test_zillen_import_matches_published_method_and_rises_with_pressure(tmp_path):
    files = sorted(REAL_DATA.glob("O-ring_*bar.csv"))
    rec = import_zillen(files)
    out = write_recording(rec, tmp_path / "zillen.h5")
    back = read_recording(out)
    mean_friction = {}
    for tid, test in back.tests.items():
        raw = np.loadtxt(REAL_DATA / test.attrs["source_file"])[15:]
        # Published method: F_f = F - p_gauge * A.
        f_pub = raw[:, 6] - raw[:, 5] * 1e5 * ZILLEN_PISTON_AREA
        f_imp = test.data["F"] - (test.data["p_A"] - P_ATM) * ZILLEN_PISTON_AREA
        np.testing.assert_allclose(f_imp, f_pub, atol=1e-9)
        assert test.configuration == "cylinder_driven"
        assert np.all(test.data["p_A"] > P_ATM)
        assert np.ptp(test.data["x"]) == pytest.approx(np.ptp(raw[:, 4]) * 1e-3)
        v = np.gradient(test.data["x"], test.data["t"])
        moving = np.abs(v) > 5e-3
        mean_friction[test.attrs["nominal_pressure_bar_gauge"]] = float(np.mean(np.abs(f_imp[moving] - np.median(f_imp[moving]))))
    p = sorted(mean_friction)
    assert p == [1.0, 3.0, 5.0, 7.0]
    assert mean_friction[7.0] > mean_friction[1.0]


@needs_real
def test_zillen_source_files_untouched(tmp_path):
    import hashlib

    f = REAL_DATA / "PK_3bar.csv"
    h = hashlib.sha256(f.read_bytes()).hexdigest()
    import_zillen([f])
    assert hashlib.sha256(f.read_bytes()).hexdigest() == h


def test_zillen_import_reads_any_seal_and_decimal_pressures(tmp_path):
    """File names beyond the published set: a seal name with a space, decimal pressures
    written 2.5 or 2p5. The columns convert as for the published files (no real data needed)."""
    n = 40
    raw = np.zeros((n, 7))
    raw[:, 0] = np.arange(n) * 10.0  # ms
    raw[:, 4] = np.linspace(10.0, 30.0, n)  # laser position, mm
    raw[:, 5] = 2.5  # bar gauge
    raw[:, 6] = np.linspace(-5.0, 5.0, n)  # N
    files = [tmp_path / "X ring_2p5bar.csv", tmp_path / "Quad_4.5bar.csv"]
    for f in files:
        np.savetxt(f, raw)
    rec = import_zillen(files)
    assert sorted(rec.tests) == ["zillen_Quad_4p5bar", "zillen_Xring_2p5bar"]
    a = rec.tests["zillen_Xring_2p5bar"]
    assert a.attrs["seal"] == "X ring" and a.attrs["nominal_pressure_bar_gauge"] == 2.5
    assert rec.tests["zillen_Quad_4p5bar"].attrs["nominal_pressure_bar_gauge"] == 4.5
    assert a.data["t"][0] == 0.0 and a.data["t"][1] == pytest.approx(0.01, abs=1e-12)
    assert len(a.data["t"]) == n - 15
    np.testing.assert_allclose(a.data["p_A"], 2.5e5 + P_ATM)
    # x is minus the laser position, centred on the kept samples' mid-stroke.
    kept = raw[15:, 4]
    np.testing.assert_allclose(a.data["x"], -(kept - 0.5 * (kept.max() + kept.min())) * 1e-3, atol=1e-12)
    assert a.data["x"][0] > 0 > a.data["x"][-1]
    write_recording(rec, tmp_path / "out.h5")  # the ids are valid test ids
    with pytest.raises(RecordingError, match="2bars"):
        bad = tmp_path / "PK_2bars.csv"
        np.savetxt(bad, raw)
        import_zillen([bad])


def test_labview_import_with_calibration(tmp_path):
    t = np.arange(0, 0.5, 1e-3)
    volts = np.column_stack([t, np.full_like(t, 6.0), np.full_like(t, 6.0), np.linspace(0.0, 5.0, len(t))])
    log = tmp_path / "charge.txt"
    np.savetxt(log, volts, delimiter="\t", header="t\tu\tps\tpv", comments="")
    cal = tmp_path / "cal.toml"
    cal.write_text('[columns]\norder = ["t", "u", "p_supply", "p_vessel"]\nskip_rows = 1\n'
                   '[sensors.p_supply]\ngain = 1e5\ngauge = true\n[sensors.p_vessel]\ngain = 1e5\ngauge = true\n')
    attrs = tmp_path / "attrs.json"
    attrs.write_text(json.dumps({"defaults": {"kind": "orifice_charge", "configuration": "vessel", "channel": "A",
                                              "control_rate_hz": 100.0, "vessel_volume_m3": 4e-4}}))
    rec = import_labview([log], cal, attrs)
    v = rec.tests["charge"]
    assert v.data["p_supply"][0] == pytest.approx(7e5)
    assert v.data["p_vessel"][-1] == pytest.approx(6e5)
    write_recording(rec, tmp_path / "out.h5")


def test_csv_import_converts_units_and_refuses_unknown_ones(tmp_path):
    t = np.arange(0, 0.2, 1e-3)
    csv = tmp_path / "fixed.csv"
    np.savetxt(csv, np.column_stack([t * 1e3, np.full_like(t, 5.5), np.full_like(t, 6.0), np.full_like(t, 2.0), np.full_like(t, 3.0)]),
               delimiter=",", header="t[ms],u[V],p_supply[bar_g],p_A[bar_g],p_B[bar]", comments="")
    attrs = tmp_path / "a.json"
    attrs.write_text(json.dumps({"defaults": {"kind": "fixed_rod", "configuration": "cylinder_fixed", "control_rate_hz": 100.0}}))
    rec = import_csv([csv], attrs)
    d = rec.tests["fixed"].data
    assert d["t"][1] == pytest.approx(1e-3) and d["p_A"][0] == pytest.approx(3e5) and d["p_B"][0] == pytest.approx(3e5)
    bad = tmp_path / "bad.csv"
    bad.write_text("t[fortnight],u\n0,5\n1,5\n")
    with pytest.raises(RecordingError, match="unknown unit"):
        import_csv([bad], attrs)
