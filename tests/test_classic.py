"""The thesis's own procedures: the quasi-static friction map (section 4.3.3) recovers the
rig's Stribeck friction; Eq 4.21 and 4.23 recover A_eff from choked charge / discharge."""

from pathlib import Path

import numpy as np
import pytest

from kneeid import make_inputs, thesis_circuit
from kneeid.classic import choked_slope_area, exponential_discharge_area, friction_map, initial_friction_from_map
from kneeid.fit import perturb
from kneeid.recording import read_recording

DEFAULT = Path(__file__).resolve().parents[1] / "data" / "default.h5"


def test_friction_map_recovers_the_rig_friction_from_a_far_start():
    rec = read_recording(DEFAULT)
    ids = [t for t in rec.tests if rec.tests[t].kind == "friction"]
    start = perturb(thesis_circuit(), 1)  # friction x U(0.5, 2)
    pts = friction_map(rec, ids, start)
    assert len(pts) >= 30 and {np.sign(p["velocity"]) for p in pts} == {-1.0, 1.0}
    fitted, rep = initial_friction_from_map(start, rec, ids, log=lambda s: None)
    truth = thesis_circuit().friction
    for d in ("positive", "negative"):
        assert rep[d]["rms_N"] < 1.0
        for f, tol in (("F_sf", 0.05), ("F_cf", 0.05), ("C_vf", 0.05), ("xdot_s", 0.1), ("delta", 0.1)):
            got, want = float(getattr(getattr(fitted.friction, d), f)), float(getattr(getattr(truth, d), f))
            assert got == pytest.approx(want, rel=tol), (d, f)


def _vessel_run(circuit, u, p0):
    t = np.arange(0.0, 3.0, 1e-3)
    th = np.arange(0.0, 3.0, 1e-2)
    inp = make_inputs(t, np.full(th.shape, u), th, np.full(t.shape, 7e5), initial=(p0, 1e5, 0.0), channel=0,
                      volume=4e-4)
    return t, np.asarray(circuit.simulate("vessel", inp).signals["p_vessel"])


@pytest.mark.parametrize("u, k", [(6.6, 33), (8.0, 40)])
def test_choked_slope_recovers_the_inlet_area(u, k):
    c = thesis_circuit("theoretical")
    t, p = _vessel_run(c, u, 1.05e5)
    V = 4e-4 + float(c.vessel.dead_volume)
    A = choked_slope_area(t, p, np.full(t.shape, 7e5), V, c)
    assert A == pytest.approx(float(c.valve.A_inlet.A_eff[k]), rel=0.03)


@pytest.mark.parametrize("u, k", [(3.0, 15), (4.4, 22)])
def test_exponential_discharge_recovers_the_exhaust_area(u, k):
    c = thesis_circuit("theoretical")
    t, p = _vessel_run(c, u, 7e5)
    A = exponential_discharge_area(t, p, 4e-4 + float(c.vessel.dead_volume), c)
    assert A == pytest.approx(float(c.valve.A_exhaust.A_eff[k]), rel=0.03)


def test_per_test_flow_function_fit_recovers_the_tested_entries_and_fills_between():
    """Table 4.2's per-test fit to dP/dt on the bundled (clean-rig) data: A_eff, b and beta
    of mid and small openings near the truth; classic_valve puts them at their nodes,
    interpolates between tested nodes and leaves untested paths alone."""
    from kneeid.classic import classic_valve, flow_function_fit

    rec = read_recording(DEFAULT)
    truth = thesis_circuit()
    v = truth.valve
    for tid, path, k in (("orifice_A_charge_6p0", "A_inlet", 30), ("orifice_A_discharge_4p6", "A_exhaust", 23),
                         ("orifice_B_discharge_6p0", "B_exhaust", 30)):
        e = flow_function_fit(rec.tests[tid], truth)
        tb = getattr(v, path)
        assert e["u"] == pytest.approx(0.2 * k, abs=0.01)
        assert e["A_eff"] == pytest.approx(float(tb.A_eff[k]), rel=0.03), tid
        assert e["b"] == pytest.approx(float(tb.b[k]), abs=0.03), tid
        assert e["a"] == pytest.approx(float(tb.a[k]), abs=0.01), tid
        assert e["beta"] == pytest.approx(float(tb.beta[k]), abs=0.1), tid
    start = perturb(truth, 3)
    ids = ["orifice_A_charge_6p0", "orifice_A_charge_6p4"]
    c, rows = classic_valve(start, rec, ids, log=lambda s: None)
    assert [r["test"] for r in rows] == ids
    got = np.asarray(c.valve.A_inlet.A_eff)
    assert got[30] == pytest.approx(rows[0]["A_eff"], rel=1e-12)
    assert got[32] == pytest.approx(rows[1]["A_eff"], rel=1e-12)
    assert got[31] == pytest.approx(0.5 * (got[30] + got[32]), rel=1e-9)  # linear between tested nodes
    assert got[31] == pytest.approx(float(v.A_inlet.A_eff[31]), rel=0.05)
    np.testing.assert_array_equal(got[33:], np.asarray(start.valve.A_inlet.A_eff)[33:])
    np.testing.assert_array_equal(np.asarray(c.valve.B_inlet.A_eff), np.asarray(start.valve.B_inlet.A_eff))
