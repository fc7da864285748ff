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
    assert main(["simulate", str(out), "--out", str(tmp_path / "sim32"), "--float32"]) == 0
    res32 = json.loads((tmp_path / "sim32" / "simulate.json").read_text())["orifice_A_charge_8p0"]
    assert res32["precision"] == "float32" and res["orifice_A_charge_8p0"]["precision"] == "float64"
    # The MAE against the recording moves by far less than the sensor's noise (tens of Pa).
    assert res32["p_vessel"] == pytest.approx(res["orifice_A_charge_8p0"]["p_vessel"], abs=5.0)


def test_unknown_effect_is_refused(tmp_path, capsys):
    assert main(["generate", "--out", str(tmp_path / "x.h5"), "--effects", "gremlins"]) == 2
    err = capsys.readouterr().err
    assert "unknown effect 'gremlins'" in err and err.count("\n") == 1


def _wait_for_checkpoint(proc, path, min_iterations, timeout=300):
    import time

    import numpy as np

    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            return False
        if path.exists():
            try:
                if int(np.load(path)["iterations"]) >= min_iterations:
                    return True
            except Exception:  # noqa: BLE001 - being replaced at this instant
                pass
        time.sleep(0.1)
    return False


def test_killed_fit_resumes_to_the_same_result(tmp_path):
    """SIGINT, then SIGKILL, part-way through a fit; each rerun resumes from the checkpoint and
    the final fit.json equals that of an uninterrupted run. The input is never modified."""
    import hashlib
    import signal

    from kneeid.protocols import orifice_protocols
    from kneeid.recording import write_recording
    from kneeid.rig import VirtualRig

    protos = [p for p in orifice_protocols() if p.test_id in ("orifice_A_charge_6p6", "orifice_A_discharge_3p4")]
    assert len(protos) == 2
    rec = tmp_path / "rec.h5"
    write_recording(VirtualRig(seed=8).record(protos, output_rate_hz=200.0), rec)
    digest = hashlib.sha256(rec.read_bytes()).hexdigest()
    base = ["-m", "kneeid.cli", "fit", str(rec), "--train", "orifice", "--max-steps", "6", "--no-plots",
            "--start", "perturbed:3", "--joint-window", "5"]
    ref = subprocess.run([sys.executable, *base, "--out", str(tmp_path / "ref")], capture_output=True, text=True,
                         timeout=600)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "run"
    ck = out / "checkpoint_orifice.npz"
    # A child started from a background job inherits SIGINT ignored (and Python then installs
    # no KeyboardInterrupt handler): restore the default, as in an interactive shell.
    p = subprocess.Popen([sys.executable, *base, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert _wait_for_checkpoint(p, ck, 1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130 and "interrupted" in err and "Traceback" not in err
    p = subprocess.Popen([sys.executable, *base, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    assert _wait_for_checkpoint(p, ck, 2)
    p.kill()
    p.wait(timeout=60)
    done = subprocess.run([sys.executable, *base, "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "resumed from" in done.stdout
    a = json.loads((tmp_path / "ref" / "fit.json").read_text())
    b = json.loads((out / "fit.json").read_text())
    assert a["parameters"] == b["parameters"]
    assert a["optimizer"]["iterations"] == b["optimizer"]["iterations"]
    assert a["metrics"] == b["metrics"]
    assert (b["optimizer"]["window_s"], b["optimizer"]["joint_window_s"]) == (1.0, 5.0)
    assert hashlib.sha256(rec.read_bytes()).hexdigest() == digest


def test_fit_uses_the_first_cycle_of_a_multi_cycle_recording(tmp_path):
    """A recording of 3 command cycles per test (the reference rig captures 11): ``kneeid fit``
    fits the first cycle by default, says so, and lists the cut tests in fit.json."""
    rec = tmp_path / "rec.h5"
    assert main(["generate", "--out", str(rec), "--protocols", "orifice_A_charge_6p6", "--cycles", "3",
                 "--seed", "5", "--sample-rate", "200"]) == 0
    p = run("fit", str(rec), "--out", str(tmp_path / "fit"), "--train", "orifice", "--max-steps", "1", "--no-plots")
    assert p.returncode == 0, p.stderr
    assert "1 multi-cycle tests cut to their first cycles" in p.stdout
    assert "first 1 of 3 cycles (1000 of 3000 samples)" in p.stdout
    fj = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fj["cycles_used"] == {"orifice_A_charge_6p6": 1}
    # The orifice model was chosen on the vessel test (--flow-function / --discharge auto).
    first = fj["optimizer"]["stages"][0]
    assert first["stage"] == "orifice_model" and first["report"]["chosen"] == "extended/constant"
    assert fj["model"]["flow_function"] == "extended" and fj["model"]["discharge_coefficient"] == "constant"
