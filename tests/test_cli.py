"""The command line: user errors exit 2 with one line and no traceback; generate/info/simulate."""

import json
import subprocess
import sys

import pytest

from kneeid.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "kneeid.cli", *args], capture_output=True, text=True, timeout=600)


def test_bad_file_is_a_clean_error(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"garbage")
    p = run("info", str(bad))
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert str(bad) in p.stderr and "HDF5" in p.stderr


def test_generate_info_simulate(tmp_path):
    out = tmp_path / "rec.h5"
    assert main(["generate", "--out", str(out), "--protocols", "orifice_A_charge_8p0", "--seed", "4",
                 "--effects", 'valve_null_offset={"offset_V": 0.05}']) == 0
    assert main(["info", str(out)]) == 0
    # Refuses to overwrite its output.
    assert main(["generate", "--out", str(out), "--protocols", "orifice_A_charge_8p0"]) == 2
    assert main(["simulate", str(out), "--out", str(tmp_path / "sim")]) == 0
    res = json.loads((tmp_path / "sim" / "simulate.json").read_text())
    assert res["orifice_A_charge_8p0"]["p_vessel"] < 5e3


def test_unknown_effect_is_refused(tmp_path, capsys):
    assert main(["generate", "--out", str(tmp_path / "x.h5"), "--effects", "gremlins"]) == 2
    err = capsys.readouterr().err
    assert "unknown effect 'gremlins'" in err and err.count("\n") == 1
