"""Diagnosis pipeline: split, regimes, mismatch location, tests; one end-to-end run (slow)."""

import json

import numpy as np
import pytest

from kneeid.diagnose import _chi2_quantile, _chi2_sf, diagnosis_split, locate_mismatch, regime
from kneeid.recording import Recording, Test


def _free_rod_test(tid="free", n=400, fs=200.0):
    t = np.arange(n) / fs
    x = 0.03 * np.sin(2 * np.pi * 0.5 * t)          # reversals at t = 0.5, 1.5 s
    u = np.where(t < 1.0, 5.5, 4.5)
    data = {"t": t, "x": x, "u": u, "p_A": np.full(n, 4e5), "p_B": np.full(n, 4.5e5), "p_supply": np.full(n, 7e5)}
    return Test(tid, {"kind": "free_rod", "configuration": "cylinder_free"}, data)


def test_regimes_name_reversal_rest_steps_and_pressure():
    test = _free_rod_test()
    assert "velocity reversal" in regime(test, slice(80, 120))      # around t = 0.5 s
    assert "command step" in regime(test, slice(190, 210))
    assert "command step" not in regime(test, slice(0, 50))
    assert "high pressure" in regime(test, slice(0, 50))
    assert "mid-stroke" in regime(test, slice(0, 50))
    still = _free_rod_test()
    still.data["x"] = np.full(400, 0.075)
    assert "rest" in regime(still, slice(0, 100)) and "near a stroke end" in regime(still, slice(0, 100))


def test_mismatch_is_located_where_the_residual_is_structured(rng):
    test = _free_rod_test()
    test.data["x"] = test.data["x"] + 1e-5 * rng.standard_normal(400)
    rec = Recording(tests={"free": test})
    sim = test.data["x"].copy() - 1e-5 * rng.standard_normal(400)
    sim[200:240] += 2e-4                                   # 20x the noise over 0.2 s at t = 1.0-1.2 s
    found = locate_mismatch(rec, {"free": {"x": sim}}, window_s=0.1)
    assert found, "nothing located"
    assert found[0]["signal"] == "x" and 0.9 <= found[0]["t_start"] <= 1.2 and found[0]["score"] > 5
    # pure noise: nothing above twice the noise level
    quiet = test.data["x"] + 1e-5 * rng.standard_normal(400)
    assert locate_mismatch(rec, {"free": {"x": quiet}}, window_s=0.1) == []


def test_chi_square_tail_and_quantiles():
    assert _chi2_quantile(0.95, 1) == pytest.approx(3.8415, abs=1e-3)
    assert _chi2_quantile(0.999, 2) == pytest.approx(13.816, abs=1e-2)
    assert _chi2_sf(10.828, 1) == pytest.approx(1e-3, rel=1e-2)


def test_split_holds_out_part_of_every_configuration():
    tests = {}
    for k in range(6):
        tests[f"v{k}"] = Test(f"v{k}", {"kind": "orifice_charge", "configuration": "vessel"}, {})
    for k in range(2):
        tests[f"f{k}"] = Test(f"f{k}", {"kind": "friction", "configuration": "cylinder_free"}, {})
    tests["x"] = Test("x", {"kind": "fixed_rod", "configuration": "cylinder_fixed"}, {})
    train, held = diagnosis_split(Recording(tests=tests))
    assert set(train) | set(held) == set(tests) and not set(train) & set(held)
    assert sorted(held) == ["f1", "v1", "v4"]
    assert "x" in train
    assert diagnosis_split(Recording(tests=tests)) == (train, held)


def _vessel_recording(effects: dict, seed: int, circuit=None):
    """Six vessel tests (both channels, charge and discharge, three supply levels) from the
    virtual rig (on ``circuit``, default the thesis's) concealing ``effects``, at 200 Hz."""
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    keep = {"orifice_A_charge_5p4", "orifice_A_charge_7p0", "orifice_B_discharge_5p4", "orifice_A_discharge_4p6",
            "orifice_B_charge_4p6", "orifice_B_discharge_7p0"}
    protos = [p for p in orifice_protocols() if p.test_id in keep]
    return VirtualRig(effects=effects, seed=seed, circuit=circuit).record(protos, output_rate_hz=200.0)


_OFFSET_AND_DELAY = {"valve_null_offset": {"offset_V": 0.05}, "sensor_delay": {"signal": "p_vessel", "delay_s": 0.004}}


@pytest.mark.slow
def test_a_concealed_valve_null_offset_is_found_modelled_and_accepted(tmp_path):
    """Vessel tests only, three candidates: the hidden 0.05 V null offset ranks first, is
    accepted on the held-out tests, and its fitted offset is within 30 % of the truth."""
    import json

    from kneeid.diagnose import diagnose

    rec = _vessel_recording({"valve_null_offset": {"offset_V": 0.05}}, seed=5)
    rep = diagnose(rec, tmp_path, candidates=["valve_null_offset", "valve_leakage", "sensor_delay"], top=2,
                   max_steps=6, candidate_steps=5, log=lambda s: None, plots=True)
    top = next(f for f in rep["findings"] if f["rank"] == 1)
    assert top["effect"] == "valve_null_offset"
    assert rep["conclusion"].split("+")[0] == "valve_null_offset"
    assert top["parameters"]["offset_V"] == pytest.approx(0.05, rel=0.3)
    assert 0.0 < top["uncertainty"]["offset_V_se"] < 0.3 * 0.05
    wald = top["test"]["wald_marginal"]
    assert wald["determined"] and wald["df"] == 1 and wald["statistic"] > 10.0 * wald["critical"]
    # The reported marginal error is the test's: (value / se)^2 = W for a one-entry effect.
    assert (top["parameters"]["offset_V"] / top["uncertainty"]["offset_V_se_marginal"]) ** 2 == pytest.approx(
        wald["statistic"], rel=1e-6)
    assert "improvement" in top
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["format"] == "kneeid-diagnosis" and doc["format_version"] == 1
    assert (tmp_path / "ranking.png").exists() and (tmp_path / "report.md").exists()


@pytest.mark.slow
def test_a_second_effect_masked_by_the_first_is_scored_given_it_and_accepted_with_it(tmp_path):
    """Vessel tests concealing a 0.05 V null offset and a 4 ms delay of the vessel pressure,
    only the best-scored candidate fitted (top 1, no rival): the offset is accepted, the
    others are scored again at its fit (step 4b), the delay comes first there, and is fitted
    with the offset and accepted as the second effect, its delay within 15 % of 4 ms.

    Measured: 3.64 ms (se 0.017 ms), offset 0.0500 V (3.88 ms with the sensor offsets also
    taken out of the window starts, 3738f8e). Before a delayed channel's window starts were
    read d later (:meth:`kneeid.circuit.Circuit.sensed_initial`) the delay read 2.6-3.1 ms:
    each window's initial-state prior was centred on the first sample, which a delayed
    sensor reports from d earlier. The model with the rig's own tables and offset, only the
    sensor offsets re-fitted, was then best at 3 ms (loss 3 906, 4 221 at 4 ms); now at 4 ms
    (3 123, against 3 749 at 3 ms and 3 835 at 4.5 ms)."""
    from kneeid.diagnose import diagnose

    rec = _vessel_recording(_OFFSET_AND_DELAY, seed=6)
    rep = diagnose(rec, tmp_path, candidates=["valve_null_offset", "valve_leakage", "sensor_delay"], top=1, rivals=0,
                   max_steps=6, candidate_steps=5, log=lambda s: None, plots=False)
    [given] = rep["ranking_given"]
    first = given["given"]
    assert rep["conclusion"].split("+")[0] == first
    second = "sensor_delay" if first == "valve_null_offset" else "valve_null_offset"
    assert given["ranking"][0]["effect"] == second
    assert rep["conclusion"] == f"{first}+{second}"
    by = {f["effect"]: f for f in rep["findings"]}
    assert by["sensor_delay"]["parameters"]["delay_s"][0] == pytest.approx(0.004, rel=0.15)  # p_vessel first
    se = by["sensor_delay"]["uncertainty"]["delay_s_se"]
    assert 0.0 < se[0] < 0.3 * 0.004 and all(np.isnan(v) for v in se[1:])  # only p_vessel recorded
    assert by["valve_null_offset"]["parameters"]["offset_V"] == pytest.approx(0.05, rel=0.3)
    assert by[second]["given"]["test"]["accepted"] and by[second]["given"]["test"]["cv_lr"] > by[second]["given"]["test"]["critical"]
    assert "improvement" in by[first]


@pytest.mark.slow
def test_step_4b_fits_the_next_passing_candidate_after_its_best_is_rejected(tmp_path, monkeypatch):
    """The vessel recording of the test above (0.05 V null offset and a 4 ms p_vessel delay),
    with step 4b's ranking given the offset reordered so that valve leakage, which the rig
    does not have, comes first and passes its score test (a linearised score can rank a
    candidate that only fits the first effect's remainder first). The leakage is fitted with
    the offset and rejected; the delay, next, is then fitted and accepted, and the report
    keeps both second-effect tests, each finding with its own."""
    import kneeid.diagnose as dg

    real = dg.score_candidates
    forced = []

    def leakage_first(prob, fitter, theta, states, cands, **kw):
        ranking = real(prob, fitter, theta, states, cands, **kw)
        if "valve_null_offset" in cands:  # step 3, untouched
            return ranking
        forced.append([r["effect"] for r in ranking])
        leak = next(r for r in ranking if r["effect"] == "valve_leakage")
        rest = [r for r in ranking if r is not leak]
        leak = {**leak, "p_value": min(leak["p_value"], 1e-9)}
        return [{**r, "rank": i + 1} for i, r in enumerate([leak] + rest)]

    monkeypatch.setattr(dg, "score_candidates", leakage_first)
    rec = _vessel_recording(_OFFSET_AND_DELAY, seed=6)
    rep = dg.diagnose(rec, tmp_path, candidates=["valve_null_offset", "valve_leakage", "sensor_delay"], top=1,
                      rivals=0, max_steps=6, candidate_steps=5, log=lambda s: None, plots=False)
    assert forced, "step 4b was not reached"
    assert rep["conclusion"] == "valve_null_offset+sensor_delay"
    tests = rep["second_effects"]
    assert [t["effects"] for t in tests] == [["valve_null_offset", "valve_leakage"],
                                            ["valve_null_offset", "sensor_delay"]]
    assert not tests[0]["accepted"] and tests[0]["cv_lr"] < tests[0]["critical"]
    assert tests[1]["accepted"] and tests[1]["cv_lr"] > tests[1]["critical"]
    by = {f["effect"]: f for f in rep["findings"]}
    assert by["valve_leakage"]["given"]["test"] == tests[0] and not by["valve_leakage"]["accepted"]
    assert by["sensor_delay"]["given"]["test"] == tests[1] and by["sensor_delay"]["accepted"]
    assert by["valve_null_offset"]["given"]["test"] == tests[1]
    assert by["sensor_delay"]["parameters"]["delay_s"][0] == pytest.approx(0.004, rel=0.15)


def test_influence_check_takes_away_the_most_influential_tests_gain_only():
    """The cross-validated LR less its largest single-test share: the clean bundled data's
    valve leakage (one test 76.5 of 77.2, cross-validated 38.1 with the held-out tests) drops
    below any critical value; a gain spread over the tests keeps all but that share; a largest
    share that is a loss takes nothing away."""
    from kneeid.diagnose import _loo_shares, _without_largest

    shares = _loo_shares({"a": 10.0, "b": 19.0, "c": np.nan, "d": 30.0},
                         {"a": 48.25, "b": 20.0, "c": 5.0, "d": 31.0}, 1.0)
    assert shares == {"a": pytest.approx(76.5), "b": pytest.approx(2.0), "d": pytest.approx(2.0)}
    assert _without_largest(38.1, shares) == pytest.approx(38.1 - 76.5)
    assert _without_largest(1245.0, {"x": 310.0, "y": 300.0, "z": 250.0}) == pytest.approx(935.0)
    assert _without_largest(-5.0, {"x": -1.0, "y": -4.0}) == pytest.approx(-5.0)
    assert _without_largest(12.0, {}) == pytest.approx(12.0)


def test_the_best_scored_candidates_rival_in_its_regime_is_fitted_too():
    """Top 2 by score, then the best-scored of the rest that shares a regime with the first:
    frictional lag first (velocity reversal) brings presliding (velocity reversal, rest), not
    the better-scored pressure dependence (high / low pressure)."""
    from kneeid.diagnose import fitted_candidates

    order = ["frictional_lag", "valve_leakage", "pressure_dependent_friction", "tube_dynamics", "presliding",
             "piston_leakage"]
    ranking = [{"effect": n, "rank": i + 1} for i, n in enumerate(order)]
    assert fitted_candidates(ranking, 2) == ["frictional_lag", "valve_leakage", "presliding"]
    assert fitted_candidates(ranking, 2, rivals=0) == ["frictional_lag", "valve_leakage"]
    assert fitted_candidates(ranking, 2, rivals=5) == ["frictional_lag", "valve_leakage", "presliding"]
    # valve leakage (small opening, rest): piston leakage is already fitted, presliding next.
    assert fitted_candidates(ranking[1:], 5) == order[1:] and fitted_candidates(ranking[1:], 3) == [
        "valve_leakage", "pressure_dependent_friction", "tube_dynamics", "presliding"]
    assert fitted_candidates([], 3) == []


def test_further_candidates_are_those_not_fitted_whose_score_test_passes_in_ranking_order():
    from kneeid.diagnose import further_candidates

    ranking = [{"effect": n, "p_value": p} for n, p in (("supply_pressure_droop", 1e-30), ("tube_dynamics", 1e-20),
                                                         ("heat_transfer", 1e-10), ("valve_null_offset", 2e-5),
                                                         ("presliding", 0.2), ("valve_leakage", 1.5e-4))]
    fitted = ["supply_pressure_droop", "tube_dynamics", "heat_transfer"]
    assert further_candidates(ranking, fitted, 1e-3) == ["valve_null_offset", "valve_leakage"]
    assert further_candidates(ranking, fitted, 1e-4) == ["valve_null_offset"]
    assert further_candidates(ranking, [r["effect"] for r in ranking], 1.0) == []
    assert further_candidates(ranking, fitted[:1], 1e-6) == ["tube_dynamics", "heat_transfer"]


def test_schur_score_is_the_loss_decrease_of_a_linear_problem(rng):
    # Linear least squares, r = J theta - y: at the nuisance optimum with the candidates at 0,
    # the score of a block equals RSS(nuisance) - RSS(nuisance + block), exactly.
    from kneeid.diagnose import _schur_scores

    n = 400
    N = rng.standard_normal((n, 6))
    N[:, 5] = N[:, 4] + 1e-3 * rng.standard_normal(n)          # an ill-conditioned nuisance pair
    E1 = rng.standard_normal((n, 1)) + 0.5 * N[:, :1]          # partly confounded with the nuisance
    E2 = rng.standard_normal((n, 2))
    E3 = N[:, 1:3] @ np.array([[1.0], [-2.0]])                  # inside the nuisance span
    y = N @ rng.standard_normal(6) + 0.3 * E1[:, 0] + 0.1 * rng.standard_normal(n)
    J = np.hstack([N, E1, E2, E3])
    a = np.linalg.lstsq(N, y, rcond=None)[0]
    theta = np.concatenate([a, np.zeros(4)])
    r = J @ theta - y
    A, g = J.T @ J, J.T @ r
    nuis = np.arange(6)
    blocks = [np.array([6]), np.array([7, 8]), np.array([9])]
    rss = lambda X: float(np.sum((X @ np.linalg.lstsq(X, y, rcond=None)[0] - y) ** 2))
    got = _schur_scores(A, g, nuis, blocks, np.zeros(10, bool))
    for (stat, step, conf, df), cols in zip(got[:2], [E1, E2]):
        assert stat == pytest.approx(rss(N) - rss(np.hstack([N, cols])), rel=1e-6)
        assert not conf and df == cols.shape[1]
    assert got[0][1][0] == pytest.approx(np.linalg.lstsq(np.hstack([N, E1]), y, rcond=None)[0][-1], rel=1e-6)
    assert got[2][0] == 0.0 and got[2][2] and got[2][3] == 0  # spanned by the nuisance: no credit
    # A block entry no residual depends on (a delay of an unrecorded signal) adds no degree
    # of freedom and leaves the statistic as it was.
    Jz = np.hstack([J, np.zeros((n, 1))])
    Az, gz = Jz.T @ Jz, Jz.T @ r
    [(stat_z, _, conf_z, df_z)] = _schur_scores(Az, gz, nuis, [np.array([6, 10])], np.zeros(11, bool))
    assert df_z == 1 and not conf_z and stat_z == pytest.approx(got[0][0], rel=1e-9)
    # A magnitude >= 0 whose data want it negative scores 0 (active set).
    neg = _schur_scores(A, -g, nuis, blocks[:1], np.ones(10, bool))[0]
    assert neg[0] == 0.0


def test_held_entries_stay_at_their_start_and_the_rest_is_refitted():
    """The candidate-start profile of the diagnosis re-fits the nominal parameters with the
    candidate's magnitude held (``_Fitter.run(hold=...)``); released, the magnitude moves."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, _transfer
    from kneeid.fit import _sigmas
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in orifice_protocols() if p.test_id in {"orifice_A_charge_5p4", "orifice_A_discharge_4p6"}]
    rec = VirtualRig(effects={"valve_null_offset": {"offset_V": 0.03}}, seed=8).record(protos, output_rate_hz=200.0)
    ids = list(rec.tests)
    prob = _problem(thesis_circuit(), ["valve_null_offset"])
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    free = ("valve_null_offset",)
    idx = prob.effect_slices["valve_null_offset"]
    th0 = _theta_at(prob, {"valve_null_offset": {"offset_V": 0.01}})
    L0 = tr.loss(th0, {}, free)
    th_h, st_h, _, _, _ = tr.run(th0, {}, free, 2, lambda s: None, hold=idx)
    # Held by a prior of precision 1e12 (theta units), so to within gradient / 1e12.
    assert np.allclose(th_h[idx], th0[idx], rtol=1e-4, atol=0.0)
    assert tr.loss(th_h, st_h, free) < L0
    assert np.max(np.abs(np.delete(th_h - th0, idx))) > 1e-4
    th_f, _, _, _, _ = tr.run(th_h, st_h, free, 3, lambda s: None)
    c = prob.param.unpack(th_f, prob.base)
    got = float(next(e for e in c.effects if e.name == "valve_null_offset").offset_V)
    assert abs(got - 0.03) < abs(0.01 - 0.03)
    # _transfer copies by name and leaves the rest.
    out = _transfer(np.array([1.0, 2.0]), ["a", "b"], ["b", "c"], np.array([7.0, 8.0]))
    assert out.tolist() == [2.0, 8.0]


def test_profile_walks_each_ray_with_held_magnitudes_and_stops_once_the_loss_rises():
    """``profile_start``: the null first; along the probe's ray (valve null offset 0.02 V per
    step) the concealed 0.03 V offset makes the first point better than the null and the walk
    stops once the loss rises (by 0.08 V at the latest, never 0.16 V); a wrong-signed
    score estimate's ray is worse than the null throughout and walks on only while its loss
    falls (measured: null 2.91e5, probe x 1 1.18e5, x 2 1.20e5 (stop); estimate x 1 3.53e5,
    x 2 2.97e5, x 4 3.42e5 (stop)); a right-signed estimate of 2 mV, far short, walks on past
    x 4 while its loss falls (measured: 2.8e5, 2.5e5, 2.1e5, 1.3e5, x 16 4.8e4, x 32 6.3e5
    (stop)). The least point bracketed on its ray, one more point at the parabola's vertex
    lands near the truth (measured: probe x 1.49, 0.0297 V, 5.8e3; estimate x 14.5, 0.0291 V,
    7.7e3)."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, profile_start
    from kneeid.fit import _sigmas
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in orifice_protocols() if p.test_id in {"orifice_A_charge_5p4", "orifice_A_discharge_4p6"}]
    rec = VirtualRig(effects={"valve_null_offset": {"offset_V": 0.03}}, seed=8).record(protos, output_rate_hz=200.0)
    ids = list(rec.tests)
    name = "valve_null_offset"
    # The null is the nominal model fitted to convergence (as the diagnosis's control fit is;
    # 24 steps: after 10 its loss was 1.5x the converged one, and the landscape along the rays
    # then tells of the unfinished fit, not of the offset).
    nom = _problem(thesis_circuit(), [])
    th_c, st_c, _, _, conv = _Fitter(nom, rec, ids, _sigmas(rec, ids), 1.0).run(_theta_at(nom, {}), {}, (), 40,
                                                                                   lambda s: None)
    assert conv
    prob = _problem(nom.param.unpack(th_c, nom.base), [name])
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    wrong = _theta_at(prob, {name: {"offset_V": -0.01}})[prob.effect_slices[name]]
    prof = profile_start(tr, prob, name, st_c, wrong, None, 2, log=lambda s: None)
    labels = [p["start"] for p in prof]
    assert labels[0] == "null"
    by = {p["start"]: p for p in prof}
    probe = [lab for lab in labels if lab.startswith("probe")]
    assert probe[:2] == ["probe x 1", "probe x 2"] and "probe x 8" not in probe
    assert by["probe x 1"]["loss"] < 0.5 * by["null"]["loss"]
    for ray, n_factors in (("probe", 7), ("score estimate", 7)):
        losses = [by[lab]["loss"] for lab in labels if lab.startswith(ray)]
        assert all(b <= a for a, b in zip(losses[:-2], losses[1:-1]))     # walked on while it fell
        assert len(losses) == n_factors or losses[-1] > losses[-2]         # stopped: the loss rose
    for lab in probe:                                       # magnitudes held at f x probe
        f = float(lab.split("x ")[1])
        assert by[lab]["parameters"]["offset_V"] == pytest.approx(0.02 * f, rel=1e-4)  # pin prior 1e12
    est = [lab for lab in labels if lab.startswith("score estimate")]
    assert est[:2] == ["score estimate x 1", "score estimate x 2"]
    assert min(by[lab]["loss"] for lab in est) > by["null"]["loss"]
    best = min(prof, key=lambda p: p["loss"])
    assert 0.015 <= best["parameters"]["offset_V"] <= 0.045
    # The parabolic step between null, x 1 and x 2 of the probe's ray.
    walked = min((p for p in prof if not p["start"].startswith("parabola")), key=lambda p: p["loss"])
    assert prof[-1]["start"].startswith("parabola probe x ") and best is prof[-1]
    assert prof[-1]["parameters"]["offset_V"] == pytest.approx(0.03, abs=0.003)
    assert prof[-1]["loss"] < 0.2 * walked["loss"]
    # A right-signed estimate far short of the offset walks on past x 4 while its loss falls.
    short = _theta_at(prob, {name: {"offset_V": 0.002}})[prob.effect_slices[name]]
    prof = profile_start(tr, prob, name, st_c, short, None, 2, log=lambda s: None)
    est = [p for p in prof if p["start"].startswith("score estimate")]
    assert [p["start"] for p in est[:4]] == [f"score estimate x {f}" for f in (1, 2, 4, 8)]
    assert all(b["loss"] < a["loss"] for a, b in zip(est[:4], est[1:4]))
    best = min(est, key=lambda p: p["loss"])
    assert 0.015 <= best["parameters"]["offset_V"] <= 0.045
    assert prof[-1]["start"].startswith("parabola score estimate x ")
    assert prof[-1]["parameters"]["offset_V"] == pytest.approx(0.03, abs=0.003)
    assert prof[-1]["loss"] < 0.5 * best["loss"]


def test_cold_start_screens_each_start_held_and_releases_the_best():
    """``cold_start``: from each start of the nuisance parameters (the thesis values, and the
    same with a friction level moved), each start of the effect is screened with its magnitude
    held, and the best-screened one is released: a 0.03 V valve null offset, started at
    +0.02 V and at the wrong-signed -0.02 V (measured: screened losses 3.8e5 and 2.2e6,
    released fit 975 at 0.0300 V)."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, cold_start
    from kneeid.fit import _sigmas
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in orifice_protocols() if p.test_id in {"orifice_A_charge_5p4", "orifice_A_discharge_4p6"}]
    rec = VirtualRig(effects={"valve_null_offset": {"offset_V": 0.03}}, seed=8).record(protos, output_rate_hz=200.0)
    ids = list(rec.tests)
    name = "valve_null_offset"
    prob = _problem(thesis_circuit(), [name])
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    th_s = _theta_at(prob, {})
    lines = []
    th_far = th_s.copy()
    i = prob.names.index("friction.positive.F_cf")
    th_far[i] += 1.0                                          # another nuisance start
    th, st, screen = cold_start(tr, prob, name, [("a", th_s), ("b", th_far)],
                                ({"offset_V": -0.02}, {"offset_V": 0.02}), 2, 6, None, log=lines.append)
    assert [p["start"] for p in screen] == ["a: offset_V -0.02", "a: offset_V 0.02", "b: offset_V -0.02",
                                            "b: offset_V 0.02"]
    assert screen[1]["loss"] < 0.5 * screen[0]["loss"]
    assert screen[3]["loss"] < 0.5 * screen[2]["loss"]
    assert any(s.startswith("    cold:") for s in lines)       # the released fit ran
    c = prob.param.unpack(th, prob.base)
    offset = next(e.values() for e in c.effects if e.name == name)["offset_V"]
    assert offset == pytest.approx(0.03, abs=0.002)
    assert tr.loss(th, st, (name,)) < 0.01 * screen[1]["loss"]
    # A start whose every solve fails is no start: nothing is released.
    bad = cold_start(tr, prob, name, [("nan", np.full_like(th_s, np.nan))], ({"offset_V": 0.02},), 0, 1, None,
                     log=lambda s: None)
    assert bad[0] is None and len(bad[2]) == 1


def test_no_candidates_no_ranking():
    from kneeid.diagnose import score_candidates

    assert score_candidates(None, None, np.zeros(3), {}, []) == []


@pytest.mark.parametrize("offset", [-0.03, 0.03])
def test_a_signed_candidate_is_scored_from_both_sides_of_its_null(offset):
    """``score_candidates``: a candidate with a signed parameter (the valve null offset, probe
    +0.02 V) is also scored from its probe mirrored about the null and keeps the larger
    statistic, p-value doubled; the side that wins is the concealed offset's sign, and so is
    its linearised estimate (measured, seed 9: -0.03 V scored 1 603 from +0.02 V and 5 971
    from -0.02 V, estimate -0.052 V; +0.03 V scored 14 026 and 188, estimate +0.017 V). An
    unsigned candidate (valve leakage) is scored from its probe alone."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, score_candidates
    from kneeid.fit import _sigmas
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in orifice_protocols() if p.test_id in {"orifice_A_charge_5p4", "orifice_A_discharge_4p6"}]
    rec = VirtualRig(effects={"valve_null_offset": {"offset_V": offset}}, seed=9).record(protos, output_rate_hz=200.0)
    ids = list(rec.tests)
    nom = _problem(thesis_circuit(), [])
    tr_n = _Fitter(nom, rec, ids, _sigmas(rec, ids), 1.0)
    th_c, st_c, _, _, _ = tr_n.run(_theta_at(nom, {}), {}, (), 10, lambda s: None)
    names = ["valve_null_offset", "valve_leakage"]
    prob = _problem(nom.param.unpack(th_c, nom.base), names)
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    lines = []
    ranking = score_candidates(prob, tr, _theta_at(prob, {}), st_c, names, log=lines.append)
    assert sum(line.startswith("  score pass") for line in lines) == 2
    by = {r["effect"]: r for r in ranking}
    off, leak = by["valve_null_offset"], by["valve_leakage"]
    assert set(leak["score_by_side"]) == {"1"} and leak["probe_side"] == 1
    assert set(off["score_by_side"]) == {"1", "-1"}
    side = int(np.sign(offset))
    assert off["probe_side"] == side
    assert off["score_by_side"][str(side)] > 2.0 * off["score_by_side"][str(-side)]
    assert off["score"] == off["score_by_side"][str(side)]
    assert off["p_value"] == pytest.approx(min(1.0, 2.0 * _chi2_sf(off["score_quasi"], off["df"])), rel=1e-12)
    assert 0.1 * abs(offset) < side * off["estimate"][0] < 3.0 * abs(offset)
    assert [r["rank"] for r in ranking] == [1, 2]


def test_pair_starts_combine_the_members_fits_by_name():
    from types import SimpleNamespace

    from kneeid.diagnose import _pair_starts

    # Single fits: nuisance "g" plus their own effect; the pair problem has g, e1, e2.
    f1 = {"theta": np.array([1.0, 0.3]), "states": {"w": 1.0},
          "problem": SimpleNamespace(names=["g", "e1"], effect_slices={"e1": np.array([1])})}
    f2 = {"theta": np.array([2.0, 0.7]), "states": {"w": 2.0},
          "problem": SimpleNamespace(names=["g", "e2"], effect_slices={"e2": np.array([1])})}
    cp = SimpleNamespace(names=["g", "e1", "e2"], effect_slices={"e1": np.array([1]), "e2": np.array([2])})
    starts = _pair_starts(("e1", "e2"), {("e1",): f1, ("e2",): f2}, cp, np.array([0.0, 0.0, 0.0]))
    got = [(th.tolist(), st["w"]) for th, st in starts]
    assert got == [([1.0, 0.3, 0.0], 1.0), ([1.0, 0.3, 0.7], 1.0), ([2.0, 0.0, 0.7], 2.0), ([2.0, 0.3, 0.7], 2.0)]


def _driven_test(tid, n=300, fs=100.0):
    t = np.arange(n) / fs
    x = 0.02 * np.sin(2 * np.pi * 0.5 * t)
    data = {"t": t, "x": x, "p_A": np.full(n, 3e5), "p_B": np.full(n, 1e5), "F": np.zeros(n)}
    return Test(tid, {"kind": "seal_friction", "configuration": "cylinder_driven", "piston_area_m2": 4.9e-4}, data)


def test_force_offset_is_held_where_no_test_separates_it_from_the_friction_levels():
    # On a driven rod a constant F offset equals shifting friction between the two directions'
    # levels; without a fixed-rod test the diagnosis holds it at zero (and fits it otherwise).
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem

    rec = Recording(tests={"a": _driven_test("a"), "b": _driven_test("b")})
    prob = _problem(thesis_circuit(), [])
    fitter = _Fitter(prob, rec, ["a"], {"F": 0.1}, 1.0)
    i = prob.names.index("effects.sensor_offsets.o_F")
    assert list(fitter.held) == [i]
    assert fitter.lm(()).Q[i, i] >= 1e12
    rec.tests["c"] = Test("c", {"kind": "fixed_rod", "configuration": "cylinder_fixed"}, {})
    assert len(_Fitter(prob, rec, ["a"], {"F": 0.1}, 1.0).held) == 0


def test_driven_rod_jacobian_with_an_effect_state_on_several_devices():
    """The window Jacobians of a driven rod whose candidate carries a state (frictional lag:
    the driven solve's implicit steps) run with the suite's two CPU devices (before the fix,
    shard_map failed to trace the Newton step's linear solve on the Zillen recordings)."""
    import jax

    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at

    assert len(jax.local_devices()) >= 2
    rec = Recording(tests={"a": _driven_test("a"), "b": _driven_test("b")})
    name = "frictional_lag"
    prob = _problem(thesis_circuit(), [name])
    fitter = _Fitter(prob, rec, ["a", "b"], {"F": 0.1}, 1.0)
    lm = fitter.lm((name,))
    f, A, g = lm.normal_equations(fitter.full(_theta_at(prob, {name: {"tau_s": 0.01}}), {}, (name,)))
    i = int(prob.effect_slices[name][0])
    assert np.isfinite(f) and np.all(np.isfinite(A)) and np.all(np.isfinite(g))
    assert A[i, i] > 0.0                                   # the lag moves the force
    assert not lm.failures
    # Whole-test simulation of the same circuit (diagnosis step 5) on the same devices.
    from kneeid.fit import simulate_tests

    c = prob.param.unpack(_theta_at(prob, {name: {"tau_s": 0.01}}), prob.base)
    sims = simulate_tests(c, rec, ["a", "b"])
    assert all(np.all(np.isfinite(s["F"])) for s in sims.values())


def _ar1(rng, shape, rho):
    e = rng.standard_normal(shape)
    x = np.zeros(shape)
    x[..., 0] = e[..., 0]
    for t in range(1, shape[-1]):
        x[..., t] = rho * x[..., t - 1] + np.sqrt(1.0 - rho**2) * e[..., t]
    return x


def test_correlation_factor_is_the_long_run_variance_ratio_along_the_fitted_change(rng):
    """tau = d^T Omega d / (phi d^T d): for AR(1) residuals (rho 0.8) and a constant change d
    over 50-sample windows, (1/T) sum_{t,t'} rho^|t - t'| = 8.20; white residuals 1; a change
    alternating sign sample to sample (1 - rho) / (1 + rho) ~ 0.11 (measured 0.145 with the
    window edges); two signals carrying the same noise and the same change 2."""
    from kneeid.diagnose import correlation_factor

    W, T, rho = 400, 50, 0.8
    key = ("cylinder_free", ("x",), T)
    r = _ar1(rng, (W, 1, T), rho)
    const = np.full((W, 1, T), 0.01)
    k = np.arange(T)
    exact = np.sum(rho ** np.abs(k[:, None] - k[None, :])) / T
    assert correlation_factor([(key, r)], [(key, r + const)], huber=None) == pytest.approx(exact, rel=0.08)
    w = rng.standard_normal((W, 1, T))
    assert correlation_factor([(key, w)], [(key, w + const)], huber=None) == pytest.approx(1.0, abs=0.06)
    alt = 0.01 * (-1.0) ** k * np.ones((W, 1, T))
    assert correlation_factor([(key, r)], [(key, r + alt)], huber=None) < 0.25
    key2 = ("cylinder_free", ("p_A", "p_B"), T)
    two = np.concatenate([w, w], axis=1)
    assert correlation_factor([(key2, two)], [(key2, two + 0.01)], huber=None) == pytest.approx(2.0, abs=0.12)
    with pytest.raises(ValueError, match="same windows"):
        correlation_factor([(key, r)], [(key, r[:10])])


def test_null_refit_hands_an_effect_the_nominal_model_can_express_back_to_the_nuisance():
    """A uniform 7-node position table (c = 0.03 at every node) with the Stribeck levels
    F_sf, F_cf, C_vf divided by 1.03 is exactly the nominal model: the effect is a friction
    scale the nuisance represents. Set to its null with the nuisance left where they are, the
    loss is many times the point's (the effect is credited with what the nuisance
    compensated); the damped Gauss-Newton projection onto the nuisance recovers most of it,
    and nominal-model iterations from there do at least as well as the point (measured:
    point 1 652, naive drop 5 331, projected 1 497, + 2 iterations 114: the thesis values are
    not this recording's optimum)."""
    import equinox as eqx

    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, null_refit
    from kneeid.fit import _sigmas
    from kneeid.protocols import friction_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in friction_protocols() if p.test_id == "friction_07"]
    rec = VirtualRig(seed=3).record(protos, output_rate_hz=100.0)
    ids = list(rec.tests)
    name = "position_dependent_friction"
    levels = ("F_sf", "F_cf", "C_vf")
    c0 = thesis_circuit()
    scaled = c0
    for br in ("positive", "negative"):
        for f in levels:
            scaled = eqx.tree_at(lambda c: getattr(getattr(c.friction, br), f), scaled,
                                 getattr(getattr(c0.friction, br), f) / 1.03)
    prob = _problem(scaled, [name])
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    free = (name,)
    idx = prob.effect_slices[name]
    th = _theta_at(prob, {name: {"c": [0.03] * 7}})
    L = tr.loss(th, {}, free)
    L_nominal = _Fitter(_problem(c0, [name]), rec, ids, _sigmas(rec, ids), 1.0).loss(
        _theta_at(_problem(c0, [name]), {}), {}, ())
    assert L == pytest.approx(L_nominal, rel=1e-6)                 # the same model
    tr.lm(free).normal_equations(tr.full(th, {}, free))            # the linearisation at the point
    naive = th.copy()
    naive[idx] = _theta_at(prob, {})[idx]
    L_naive = tr.loss(naive, {}, ())
    th0, st0 = null_refit(tr, prob, free, th, {}, 0, lambda s: None)
    assert np.all(th0[idx] == _theta_at(prob, {})[idx])
    L_proj = tr.loss(th0, st0, ())
    th2, st2 = null_refit(tr, prob, free, th, {}, 2, lambda s: None)
    L2 = tr.loss(th2, st2, ())
    assert L_naive > 2.0 * L
    assert L_proj < L + 0.2 * (L_naive - L)
    assert L2 < 1.1 * L


def test_null_refit_starts_from_the_effect_dropped_where_the_projection_fits_worse():
    """The same recording and table, now with the Stribeck levels at the thesis values: the
    table's uniform 3 % is a friction excess the nuisance did not compensate, so the effect
    set to its null with the nuisance as they are is the better start, and the projection,
    which raises the levels by about 3 % to make up for the table it drops, fits worse.
    null_refit then starts from the former (checked by one loss each); the test above is the
    case where the projection wins. Measured: the point 8 434, the effect dropped 1 652, the
    projection 8 271."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, null_refit
    from kneeid.fit import _sigmas
    from kneeid.protocols import friction_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in friction_protocols() if p.test_id == "friction_07"]
    rec = VirtualRig(seed=3).record(protos, output_rate_hz=100.0)
    ids = list(rec.tests)
    name = "position_dependent_friction"
    prob = _problem(thesis_circuit(), [name])
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    free = (name,)
    idx = prob.effect_slices[name]
    th = _theta_at(prob, {name: {"c": [0.03] * 7}})
    tr.lm(free).normal_equations(tr.full(th, {}, free))            # the linearisation at the point
    plain = th.copy()
    plain[idx] = _theta_at(prob, {})[idx]
    L_plain = tr.loss(plain, {}, ())
    lines = []
    th0, st0 = null_refit(tr, prob, free, th, {}, 0, lines.append)
    assert np.array_equal(th0, plain)
    assert tr.loss(th0, st0, ()) == pytest.approx(L_plain, rel=1e-12)
    [line] = lines
    L_proj = float(line.split()[2])
    assert L_proj > 1.2 * L_plain


def test_the_first_effect_refitted_from_a_pairs_fit_keeps_it_and_hands_the_second_to_the_nuisance():
    """``null_refit(..., keep=(first,))``: from a pair's point -- a frictional lag and a
    uniform position table that, with the Stribeck levels divided by 1.1, is a friction scale
    the nuisance represents -- the second is set to its null, its projection handed to the
    nuisance and the first, and the first is trained in the re-fit, which fits at least about
    as well as the pair's point: the second effect's test is then made against that fit, not
    against the first's own (second_effect). Measured: the point 6 076, the second dropped
    with nothing re-fitted 20 943, the first re-fitted (3 iterations) 1 103. Then the pair's
    own fit from the point (:func:`kneeid.diagnose._pair_fit`)."""
    import equinox as eqx

    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, null_refit
    from kneeid.fit import _sigmas
    from kneeid.protocols import friction_protocols
    from kneeid.rig import VirtualRig

    protos = [p for p in friction_protocols() if p.test_id == "friction_07"]
    rec = VirtualRig(effects={"frictional_lag": {"tau_s": 0.02}}, seed=3).record(protos, output_rate_hz=100.0)
    ids = list(rec.tests)
    first, second = "frictional_lag", "position_dependent_friction"
    c0 = thesis_circuit()
    scaled = c0
    for br in ("positive", "negative"):
        for f in ("F_sf", "F_cf", "C_vf"):
            scaled = eqx.tree_at(lambda c: getattr(getattr(c.friction, br), f), scaled,
                                 getattr(getattr(c0.friction, br), f) / 1.1)
    prob = _problem(scaled, [first, second])
    tr = _Fitter(prob, rec, ids, _sigmas(rec, ids), 1.0)
    pair = (first, second)
    th = _theta_at(prob, {first: {"tau_s": 0.01}, second: {"c": [0.1] * 7}})
    L = tr.loss(th, {}, pair)
    tr.lm(pair).normal_equations(tr.full(th, {}, pair))            # the linearisation at the point
    naive = th.copy()
    naive[prob.effect_slices[second]] = _theta_at(prob, {})[prob.effect_slices[second]]
    L_naive = tr.loss(naive, {}, (first,))
    th1, st1 = null_refit(tr, prob, (second,), th, {}, 3, lambda s: None, keep=(first,))
    i1, i2 = prob.effect_slices[first], prob.effect_slices[second]
    assert np.allclose(th1[i2], _theta_at(prob, {})[i2], rtol=0.0, atol=1e-8)  # the second at its null (pinned)
    assert abs(th1[i1][0] - th[i1][0]) > 1e-3                      # the first trained
    L1 = tr.loss(th1, st1, (first,))
    assert L_naive > 1.5 * L
    assert L1 < 1.05 * L
    # _pair_fit: one pair iteration from the point ends far above the nominal model re-fitted
    # from it (measured 5 123 against 1 186), so the pair is fitted again from that null's
    # point, and what it returns fits at least about as well as the lower null.
    from kneeid.diagnose import _pair_fit

    lines = []
    (thp, stp), (th0, st0), (tha, sta) = _pair_fit(tr, prob, pair, th, {}, 1, 3, None, lines.append)
    plain, st_plain, *_ = tr.run(th, {}, pair, 1, lambda s: None)
    L_plain, L_p = tr.loss(plain, st_plain, pair), tr.loss(thp, stp, pair)
    L_nulls = min(tr.loss(th0, st0, ()), tr.loss(tha, sta, (first,)))
    assert L_nulls < 0.5 * L_plain
    assert any("ended lower" in m for m in lines)
    assert L_p < 1.01 * L_nulls
    assert np.allclose(tha[i2], _theta_at(prob, {})[i2], rtol=0.0, atol=1e-8)


def test_heldout_prediction_refits_what_the_fitted_tests_leave_undetermined():
    """Two vessel tests fitted (A charging at 7.0 and 7.4 V), one held out (7.2 V): the held
    test's table node (A_inlet at 7.2 V) is one no fitted window visits, the vessel pressure
    sensor's offset one all of them determine. The fit's posterior precision is zero on the
    unvisited node and positive on the offset; a held-out prediction with it as prior
    re-estimates a wrong value of the unvisited node (the loss of the plain prediction,
    parameters held, rises many times more) and holds a wrong offset to what the fitted tests
    know of it: with q = 1/2 d^2 H the fitted tests' quadratic form and p(x) = g x + 1/2 h x^2
    the held test's own (the rise of the plain prediction at x = +-d), the predictive loss
    rises by q p(d) / (q + 1/2 h d^2), the minimum over the offset of the two.

    The offset is moved by 6 posterior standard deviations (q = 18, about 40 Pa): the losses
    carry a solver noise of 0.1 to 0.5 per vessel test (the LM's sensitivity and plain solves
    differ; :meth:`kneeid.fit.SparseLM.run`). At 3 sd (q = 4.5) the rise read 1.778 against
    1.778 predicted, but 0.95 against 1.37 at 2 sd, and 1.898 against 2.258 at 3 sd in a
    variant of the window starts: luck, not agreement. Measured at 6 sd: rise 6.92 against
    7.25. The prior's scale is pinned -- twice or half H predicts 8.7 or 5.4 -- but not the
    form: without the held test's gradient, q p / (q + p) gives 6.76, within the noise too."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, posterior_precision
    from kneeid.fit import _sigmas
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    ids = ["orifice_A_charge_7p0", "orifice_A_charge_7p2", "orifice_A_charge_7p4"]
    rec = VirtualRig(seed=11).record([p for p in orifice_protocols() if p.test_id in ids], output_rate_hz=200.0)
    train, held = [ids[0], ids[2]], [ids[1]]
    prob = _problem(thesis_circuit(), [])
    sig = _sigmas(rec, ids)
    tr = _Fitter(prob, rec, train, sig, 1.0)
    th, st, _, _, _ = tr.run(_theta_at(prob, {}), {}, (), 3, lambda s: None)
    H = posterior_precision(tr, (), th, st)
    k_node = prob.names.index("valve.A_inlet.A_eff[36]")
    k_vol = prob.names.index("effects.sensor_offsets.o_p_vessel")
    assert H[k_node, k_node] == 0.0
    assert H[k_vol, k_vol] > 0.0 and H[prob.names.index("valve.A_inlet.A_eff[35]")].any()
    fh = _Fitter(prob, rec, held, sig, 1.0, pin_globals=True)
    base = fh.heldout_loss(th, prior=H)
    node = th.copy()
    node[k_node] += 0.3
    plain, pred = fh.heldout_loss(node), fh.heldout_loss(node, prior=H)
    assert plain > base + 100.0
    assert pred - base < 0.05 * (plain - base)
    vol = th.copy()
    d = 6.0 / np.sqrt(H[k_vol, k_vol])        # 1/2 d^2 H = 18
    vol[k_vol] += d
    q = 0.5 * d * d * H[k_vol, k_vol]
    rise = fh.heldout_loss(vol, prior=H) - base
    # What the held test knows of the offset, p(x) = g x + 1/2 h x^2 about the fit (not the
    # held test's own optimum: its gradient g need not vanish there), from x = +d and -d.
    at = fh.heldout_loss(th)
    p_plus = fh.heldout_loss(vol) - at
    vol[k_vol] -= 2.0 * d
    p_minus = fh.heldout_loss(vol) - at
    p_h = 0.5 * (p_plus + p_minus)                    # 1/2 h d^2
    assert p_h > 0.1 * q
    # min over y of p(y) + 1/2 H (y - d)^2, less the same at d = 0: q p(d) / (q + 1/2 h d^2).
    assert rise == pytest.approx(q * p_plus / (q + p_h), rel=0.08)


def test_leave_one_test_out_prediction_matches_the_refit_without_the_test(monkeypatch):
    """The approximate leave-one-test-out loss of a fitted test (one Newton step from the fit
    to all tests with the test's own information removed, then the test's predictive fit) is
    the loss of the exact procedure: re-fit the other tests, predict the test with their
    posterior as prior (:meth:`_Fitter.heldout_loss`). Four vessel tests (A charging at 6.8 to
    7.4 V); the 7.2 V test is the only one that visits its table node, which it then
    re-estimates itself. The two losses come from different solves (the sensitivity solve's
    and the plain one, in other batches of windows: their error control takes other steps),
    and the re-fits wander at that noise floor (a rise of the plain loss is a stall,
    fit._stop_after_step), so the solves here are at 1e-8: approximate - exact -0.03 (7.2 V)
    and -0.02 (7.4 V), against -0.38 to 0.64 at the fits' 1e-6; the prediction with the
    parameters held at the others' fit is off by 2 to 3; approximate - own fitted loss 1.1
    to 1.6."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import _Fitter, _problem, _theta_at, loo_losses, posterior_precision
    from kneeid.fit import _sigmas
    from kneeid.protocols import orifice_protocols
    from kneeid.rig import VirtualRig

    import kneeid.diagnose as kd
    from kneeid import SolverSettings

    # At the fits' 1e-6 the two solves disagree by up to ~0.6 per test (-0.38 and 0.64 seen
    # for 7.2 V as the solver's arithmetic changed); at 1e-8, by 0.03, for the same run time.
    monkeypatch.setattr(kd, "FIT_SETTINGS", SolverSettings(rtol=1e-8, atol=1e-8, adjoint="forward"))
    ids = ["orifice_A_charge_6p8", "orifice_A_charge_7p0", "orifice_A_charge_7p2", "orifice_A_charge_7p4"]
    rec = VirtualRig(seed=11).record([p for p in orifice_protocols() if p.test_id in ids], output_rate_hz=200.0)
    prob = _problem(thesis_circuit(), [])
    sig = _sigmas(rec, ids)
    tr = _Fitter(prob, rec, ids, sig, 1.0)
    th, st, _, _, _ = tr.run(_theta_at(prob, {}), {}, (), 10, lambda s: None)
    loo = loo_losses(tr, (), th, st)
    own = {t: v[3] for t, v in tr.lm(()).test_information().items()}
    assert sum(own.values()) == pytest.approx(tr.loss(th, st), rel=5e-3)
    for i in ("orifice_A_charge_7p2", "orifice_A_charge_7p4"):
        others = _Fitter(prob, rec, [t for t in ids if t != i], sig, 1.0)
        tho, sto, _, _, _ = others.run(th, st, (), 10, lambda s: None)
        fh = _Fitter(prob, rec, [i], sig, 1.0, pin_globals=True)
        exact = fh.heldout_loss(tho, prior=posterior_precision(others, (), tho, sto), steps=10)
        assert loo[i] - own[i] > 0.3
        assert loo[i] == pytest.approx(exact, abs=0.15)
        assert fh.heldout_loss(tho) - exact > 1.0


def test_long_steps_are_kept_and_resumed_only_from_the_same_start(tmp_path):
    """A rerun into the same folder loads a step's points instead of recomputing them when it
    starts from the same point with the same settings, and recomputes (and overwrites) when
    not; no temporary file is left behind."""
    from kneeid.diagnose import _cached

    calls = []

    def compute(v):
        calls.append(v)
        return [(np.array([v, 2.0]), {"window_state[a].p1": v}), (np.zeros(3), {})]

    path = tmp_path / "fits" / "x.npz"
    first = _cached(path, np.array([1.0, 8.0]), lambda: compute(1.0), lambda s: None)
    again = _cached(path, np.array([1.0, 8.0]), lambda: compute(5.0), lambda s: None)
    assert calls == [1.0]
    np.testing.assert_array_equal(again[0][0], first[0][0])
    assert again[0][1] == {"window_state[a].p1": 1.0} and again[1][1] == {}
    other = _cached(path, np.array([1.0, 4.0]), lambda: compute(3.0), lambda s: None)
    assert calls == [1.0, 3.0] and other[0][0][0] == 3.0
    assert _cached(path, np.array([1.0, 4.0, 0.0]), lambda: compute(7.0), lambda s: None)[0][0][0] == 7.0
    assert sorted(p.name for p in path.parent.iterdir()) == ["x.npz"]


def test_the_ranking_is_resumed_only_from_the_same_nominal_fit_and_candidates(tmp_path):
    """The score pass is kept in ranking.json: a rerun from the same point with the same
    candidates loads it (a non-finite field comes back as nan, not None); another point or
    another candidate list recomputes it."""
    from kneeid.diagnose import _cached_ranking

    calls = []

    def compute(v):
        calls.append(v)
        return [{"effect": "presliding", "score": v, "z": float("nan"), "df": 2, "confounded": False,
                 "estimate": [v, float("inf")], "rank": 1}]

    path = tmp_path / "ranking.json"
    first = _cached_ranking(path, np.array([1.0, 0.1 + 0.2]), ["presliding"], lambda: compute(3.5), lambda s: None)
    again = _cached_ranking(path, np.array([1.0, 0.1 + 0.2]), ["presliding"], lambda: compute(9.0), lambda s: None)
    assert calls == [3.5] and first[0]["score"] == again[0]["score"] == 3.5
    assert np.isnan(again[0]["z"]) and np.isnan(again[0]["estimate"][1]) and again[0]["confounded"] is False
    _cached_ranking(path, np.array([1.0, 0.3]), ["presliding"], lambda: compute(4.0), lambda s: None)
    _cached_ranking(path, np.array([1.0, 0.3]), ["presliding", "heat_transfer"], lambda: compute(5.0), lambda s: None)
    assert calls == [3.5, 4.0, 5.0]
    # A ranking kept by another version of the score pass is scored again.
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({k: v for k, v in doc.items() if k != "method"}))
    _cached_ranking(path, np.array([1.0, 0.3]), ["presliding", "heat_transfer"], lambda: compute(6.0), lambda s: None)
    assert calls == [3.5, 4.0, 5.0, 6.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ranking.json"]


def test_effect_standard_errors_conditional_and_marginal(monkeypatch):
    """``_effect_stderr``: the conditional error is 1 / H_ee, the marginal one 1 / (H_ee -
    H_en H_nn^-1 H_ne) over the informed, unpinned nuisance entries, both times the
    over-dispersion and in SI units (valve null offset: theta = offset / 0.1 V)."""
    import types

    import kneeid.diagnose as D

    a, b, c, phi = 4.0, 2.0, 2.5, 3.0
    H = np.zeros((4, 4))
    H[np.ix_([0, 1], [0, 1])] = [[a, c], [c, b]]
    H[2, 2] = D._PIN                  # pinned: held exactly, no share in the marginal
    H[0, 2] = H[2, 0] = 0.0           # (a pinned entry's couplings are zeroed by posterior_precision)
    monkeypatch.setattr(D, "posterior_precision", lambda *args, **kw: H)   # entry 3: no curvature
    prob = types.SimpleNamespace(effect_slices={"valve_null_offset": np.array([0])})
    out = D._effect_stderr(None, prob, {"combo": ["valve_null_offset"], "theta": None, "states": {}},
                           "valve_null_offset", phi)
    assert out["offset_V_se"] == pytest.approx(0.1 * np.sqrt(phi / a), rel=1e-10)
    assert out["offset_V_se_marginal"] == pytest.approx(0.1 * np.sqrt(phi / (a - c * c / b)), rel=1e-10)
    assert out["offset_V_se_marginal"] > 1.5 * out["offset_V_se"]
    line = D._fmt_parameter("offset_V", 0.0123, out)
    assert line.startswith("offset_V=0.0123 +- ") and float(line.split("+- ")[1]) == pytest.approx(
        out["offset_V_se_marginal"], rel=5e-4)  # four significant figures


def test_marginal_wald_discounts_what_a_collinear_nuisance_can_carry(monkeypatch):
    """``_effect_wald`` / ``_wald_test``: the statistic is d^2 (H_ee - H_en H_nn^-1 H_ne) for
    one effect entry (d its distance from the null, theta units) over the over-dispersion; a
    pinned entry carries none of it; an entry of a "log" leaf (presliding's stiffness, no null
    value) is marginalised, not tested. A nuisance at correlation 0.999 with the effect turns a
    conditional statistic of 40 into 0.08: not determined, where the conditional test passes."""
    import types

    import kneeid.diagnose as D

    N, rho, phi = 1.0e4, 0.999, 1.0
    d = np.sqrt(40.0 / N)
    H = np.zeros((4, 4))
    H[np.ix_([0, 1], [0, 1])] = N * np.array([[1.0, rho], [rho, 1.0]])
    H[2, 2] = D._PIN                      # pinned, couplings zeroed (as posterior_precision)
    monkeypatch.setattr(D, "posterior_precision", lambda *args, **kw: H)   # entry 3: no curvature
    null = np.zeros(4)
    monkeypatch.setattr(D, "_theta_at", lambda prob, values: null)
    prob = types.SimpleNamespace(effect_slices={"valve_null_offset": np.array([0])})
    th = np.array([d, 0.3, 0.0, 0.0])
    [(w, k)] = D._effect_wald(None, prob, th, {}, ["valve_null_offset"]).values()
    assert k == 1 and w == pytest.approx(d * d * N * (1.0 - rho * rho), rel=1e-8)
    assert w == pytest.approx(0.08, rel=1e-2)
    test = D._wald_test({"valve_null_offset": (w, k)}, phi, 1e-3)["valve_null_offset"]
    assert not test["determined"] and test["critical"] == pytest.approx(_chi2_quantile(0.999, 1), rel=1e-12)
    assert D._wald_test({"valve_null_offset": (d * d * N, 1)}, phi, 1e-3)["valve_null_offset"]["determined"]
    assert D._wald_test({"x": (1e9, 0)}, phi, 1e-3)["x"]["determined"] is False   # nothing informed
    # Presliding: phi (clip01, null 0) tested, k (log) marginalised: W = d_phi^2 / C_phi,phi.
    Hp = np.array([[50.0, 30.0, 10.0], [30.0, 40.0, 0.0], [10.0, 0.0, 20.0]])  # phi, k, a nuisance
    monkeypatch.setattr(D, "posterior_precision", lambda *args, **kw: Hp)
    probp = types.SimpleNamespace(effect_slices={"presliding": np.array([0, 1])})
    nullp = np.array([0.0, 0.7, 0.0])
    monkeypatch.setattr(D, "_theta_at", lambda prob, values: nullp)
    thp = np.array([0.4, 1.9, 0.2])
    [(wp, kp)] = D._effect_wald(None, probp, thp, {}, ["presliding"]).values()
    S = Hp[:2, :2] - np.outer(Hp[:2, 2], Hp[2, :2]) / Hp[2, 2]
    assert kp == 1 and wp == pytest.approx(0.4**2 / np.linalg.inv(S)[0, 0], rel=1e-10)


def test_the_markdown_report_shows_a_finding_s_derived_quantities():
    from kneeid.diagnose import report_markdown

    rep = {"recording": "r.h5", "conclusion": "valve_spool_dynamics", "seconds": 1.0,
           "baseline": {"summary": {"p_vessel": {"mae": 100.0}}}, "mismatch": [],
           "findings": [{"effect": "valve_spool_dynamics", "rank": 1, "score": 5.0, "accepted": True,
                         "parameters": {"tau_s": 0.002, "tau2_s2": 2.0877e-6},
                         "uncertainty": {"tau_s_se_marginal": 3e-5, "tau2_s2_se_marginal": 8.355e-8},
                         "derived": {"f_n_hz": 112.54, "zeta": 0.7071}}]}
    md = report_markdown(rep)
    assert "tau_s=0.002 +- 3e-05" in md
    assert "tau2_s2=2.088e-06 +- 8.355e-08" in md  # significant figures, not 6 decimals
    assert "(f_n_hz=112.5, zeta=0.7071)" in md
    assert "Fitted together" not in md
    # A concluded pair: its joint fit's magnitudes, not the second's fit alone.
    joint = {"effects": ["sensor_delay", "valve_null_offset"], "test": {"accepted": True},
             "parameters": {"sensor_delay": {"delay_s": [0.0, 0.004914]}, "valve_null_offset": {"offset_V": 0.0196}}}
    rep |= {"conclusion": "sensor_delay+valve_null_offset",
            "findings": [{"effect": "valve_null_offset", "rank": 2, "score": 7.0, "accepted": True,
                          "parameters": {"offset_V": 0.006246}, "given": joint}]}
    md = report_markdown(rep)
    assert "Fitted together: delay_s=[0.0, 0.004914], offset_V=0.0196" in md
    assert "offset_V=0.006246" in md
    rep["findings"][0]["given"] = {**joint, "test": {"accepted": False}}
    assert "Fitted together" not in report_markdown(rep)


def test_the_null_is_the_best_on_the_fitted_tests_and_its_best_predicting_equal_elsewhere():
    """Of nominal fits A (loss 100.0) and B (99.8), equal on the fitted tests at a 1-df critical
    value of 10.83, and C (120.0), not equal: the null's training loss and residuals are B's,
    its held-out loss and residuals A's (60 < 70), its left-out loss A's (110 < 112); C's
    better held-out (50) and left-out (100) losses are not used."""
    from kneeid.diagnose import equivalent_null

    fit = lambda name, L, Lh, Ll: {"model": name, "loss": L, "loss_held": Lh, "loss_loo": Ll,
                                   "loo": {"t": Ll}, "r": [name], "r_held": [name + " held"]}
    a, b, c = fit("A", 100.0, 60.0, 110.0), fit("B", 99.8, 70.0, 112.0), fit("C", 120.0, 50.0, 100.0)
    null = equivalent_null([a, b, c], phi=1.0, critical=10.83)
    assert null["loss"] == 99.8 and null["r"] == ["B"]
    assert null["loss_held"] == 60.0 and null["r_held"] == ["A held"]
    assert null["loss_loo"] == 110.0 and null["loo"] == {"t": 110.0}
    assert null["n_equal"] == 2 and null["model"].startswith("B; held out: the A")
    # A null alone, or one with no equal: itself on every test.
    assert equivalent_null([c], phi=1.0, critical=10.83)["loss_held"] == 50.0
    only_b = equivalent_null([b, c], phi=1.0, critical=10.83)
    assert (only_b["loss_held"], only_b["model"], only_b["n_equal"]) == (70.0, "B", 1)
    # A wider phi makes C an equal of B: its held-out and left-out losses are then used.
    wide = equivalent_null([a, b, c], phi=10.0, critical=10.83)
    assert (wide["loss"], wide["loss_held"], wide["loss_loo"], wide["n_equal"]) == (99.8, 50.0, 100.0, 3)


def test_nominal_fit_fits_the_thesis_model_to_the_fitted_tests_and_is_resumed(tmp_path):
    """Step 1 of the diagnosis on its own: on a clean rig the nominal fit takes its start's
    loss down to the noise (2 L / n near 1: the residuals are scaled by the noise levels),
    writes nominal.npz, and a second call resumes it without a solve."""
    from kneeid.diagnose import nominal_fit

    rec = _vessel_recording({}, seed=11)
    lines = []
    nf = nominal_fit(rec, str(tmp_path / "new"), max_steps=4, log=lines.append)  # a folder not yet made
    assert set(nf.train) | set(nf.held) == set(rec.tests) and nf.held
    start = nf.fitter.loss(nf.theta_starts[0][1], {})
    end = nf.fitter.loss(nf.theta, nf.states)
    n = nf.fitter.n_residuals()  # measured: 2 L / n 1.82 at the start, 0.97 fitted
    assert 2 * end / n < 1.3 < 2 * start / n, (start, end, n)
    assert 1 <= nf.iterations <= 4 and (tmp_path / "new" / "nominal.npz").exists()
    again = nominal_fit(rec, tmp_path / "new", max_steps=4, log=lines.append)
    assert any("resumed the nominal fit" in s for s in lines)
    np.testing.assert_array_equal(again.theta, nf.theta)
    assert again.fitter.loss(again.theta, again.states) == pytest.approx(end, rel=1e-12)
    np.testing.assert_allclose(np.asarray(nf.problem.param.pack(nf.circuit)), nf.theta, rtol=0, atol=1e-9)
    assert nf.orifice_model == "extended/constant" and nf.orifice_scores["extended/constant"] < 3.0


def test_the_nominal_fit_of_a_rig_built_on_another_thesis_orifice_model_reaches_the_noise():
    """A clean rig whose valve follows ISO 6358 with the thesis's ISO tables (Tables I.8-I.9):
    the nominal fit chooses that model (kneeid.compare.select_flow_model), trains only the
    columns it reads (A_eff, b) and reaches the noise. From the extended model's form the same
    fit stays far above it (measured on this recording: 2 L / n 651 after 4 iterations, 1.00 here)."""
    from kneeid import thesis_circuit
    from kneeid.diagnose import nominal_fit

    rec = _vessel_recording({}, seed=13, circuit=thesis_circuit("iso1989", "constant"))
    nf = nominal_fit(rec, max_steps=4, log=lambda s: None)
    assert nf.orifice_model == "iso1989/constant"
    assert not any(n.startswith("valve.") and (".a[" in n or ".beta[" in n) for n in nf.problem.names)
    n = nf.fitter.n_residuals()
    assert 2 * nf.fitter.loss(nf.theta, nf.states) / n < 1.3
