"""Flow-function comparison: verdicts computed from the numbers, the CLI's outputs, and
(slow) the thesis's finding reproduced on rig data generated with each flow function."""

import json

import pytest

from kneeid import thesis_circuit
from kneeid.cli import main
from kneeid.compare import SELECT_FACTOR, compare_flow, default_models, groups_for, select_flow_model, _verdict
from kneeid.protocols import dynamic_protocols, orifice_protocols
from kneeid.recording import write_recording
from kneeid.rig import VirtualRig


def test_groups_follow_table_4_2():
    assert groups_for(thesis_circuit("theoretical")) == ("valve.A_eff",)
    assert groups_for(thesis_circuit("iso1989")) == ("valve.A_eff", "valve.b")
    assert groups_for(thesis_circuit("extended")) == ("valve.A_eff", "valve.b", "valve.a", "valve.beta")
    assert groups_for(thesis_circuit("iso2013")) == ("valve.A_eff", "valve.b", "valve.beta", "valve.cracking_pressure")


def test_verdict_sentences_are_computed_from_the_numbers():
    s = lambda small, ml, sine=None: {"small": small, "medium-large": ml, "heldout": None, "sine": sine,
                                      "pressure_span": 6e5}
    v = _verdict({"theoretical/constant": s(9e3, 1.2e3), "extended/constant": s(1e3, 1.1e3, 4e3)})
    assert v[0].startswith("Small openings: extended/constant fits best by a wide margin") and "9.00x" in v[0]
    assert "agree" in v[1] and "1.10-1.20 kPa" in v[1]
    assert "2 Hz sine: extended/constant MAE 4.00 kPa" in v[2] and "3.88" in v[2]
    v = _verdict({"theoretical/constant": s(1.1e3, 9e3), "extended/constant": s(1e3, 4e3)})
    assert "narrowly" in v[0] and "differ" in v[1] and "extended/constant is best" in v[1]


def _rig_file(tmp_path, truth, ids, seed):
    protos = [p for p in orifice_protocols() + dynamic_protocols() if p.test_id in ids]
    rec = VirtualRig(seed=seed, circuit=thesis_circuit(truth)).record(protos, output_rate_hz=200.0)
    return write_recording(rec, tmp_path / f"{truth}.h5")


@pytest.mark.parametrize("truth", ["iso1989/constant", "theoretical/pugi", "extended/constant"])
def test_the_orifice_model_a_rig_follows_is_chosen_among_the_thesis_models(truth):
    """Vessel tests recorded from a rig built on one of the thesis's orifice models (its own
    appendix I tables): that model simulates them at the noise (score near 1, the sensor
    offset adding a little) and is chosen; every other model scores far worse."""
    ids = {"orifice_A_charge_5p4", "orifice_B_discharge_6p6", "orifice_A_charge_8p0"}
    protos = [p for p in orifice_protocols() if p.test_id in ids]
    rec = VirtualRig(seed=11, circuit=thesis_circuit(*truth.split("/"))).record(protos, output_rate_hz=200.0)
    lines = []
    chosen, circuit, scores = select_flow_model(rec, list(rec.tests), log=lines.append)
    assert chosen == truth and circuit.valve.flow.name == truth.split("/")[0]
    assert circuit.valve.cd.name == truth.split("/")[1]
    assert set(scores) == {f"{f}/{d}" for f in ("extended", "iso1989", "theoretical") for d in ("constant", "pugi")}
    assert scores[truth] < 3.0
    assert min(v for k, v in scores.items() if k != truth) > SELECT_FACTOR * scores[truth]
    assert lines and f"orifice model: {truth}" in lines[0]


def test_the_default_orifice_model_is_kept_without_strong_evidence():
    """Another model is chosen only where it scores SELECT_FACTOR times lower than the
    default; with no vessel test there is nothing to choose on."""
    protos = [p for p in orifice_protocols() if p.test_id == "orifice_A_charge_5p4"]
    rec = VirtualRig(seed=12, circuit=thesis_circuit("iso1989")).record(protos, output_rate_hz=200.0)
    chosen, _, scores = select_flow_model(rec, list(rec.tests), ("iso1989/constant",), log=lambda s: None)
    assert chosen == "iso1989/constant"
    ratio = scores["extended/constant"] / scores["iso1989/constant"]
    chosen, _, _ = select_flow_model(rec, list(rec.tests), ("iso1989/constant",), factor=2 * ratio, log=lambda s: None)
    assert chosen == "extended/constant"
    assert select_flow_model(rec, [], log=lambda s: None)[0::2] == ("extended/constant", {})


def test_the_orifice_model_choice_is_reused_from_its_cache_only_for_the_same_data(tmp_path, monkeypatch):
    """A resumed fit or diagnosis does not simulate the models again; changed data, another
    model list or another default does."""
    import kneeid.compare as compare

    protos = [p for p in orifice_protocols() if p.test_id == "orifice_A_charge_5p4"]
    rec = VirtualRig(seed=12, circuit=thesis_circuit("iso1989")).record(protos, output_rate_hz=200.0)
    cache = tmp_path / "orifice_model.json"
    first = select_flow_model(rec, list(rec.tests), ("iso1989/constant",), log=lambda s: None, cache=cache)
    calls = []
    real = compare.simulate_tests
    monkeypatch.setattr(compare, "simulate_tests", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = select_flow_model(rec, list(rec.tests), ("iso1989/constant",), log=lambda s: None, cache=cache)
    assert calls == [] and again[0] == first[0] == "iso1989/constant" and again[2] == first[2]
    select_flow_model(rec, list(rec.tests), ("theoretical/constant",), log=lambda s: None, cache=cache)
    assert len(calls) == 2  # another model list: both simulated
    tid = next(iter(rec.tests))
    rec.tests[tid].data["p_vessel"] = rec.tests[tid].data["p_vessel"] + 50.0
    select_flow_model(rec, list(rec.tests), ("theoretical/constant",), log=lambda s: None, cache=cache)
    assert len(calls) == 4


def test_compare_flow_cli_writes_tables_plots_and_a_consistent_verdict(tmp_path):
    f = _rig_file(tmp_path, "extended", ["orifice_A_charge_5p4", "orifice_A_charge_8p0"], 5)
    out = tmp_path / "cmp"
    assert main(["compare-flow", str(f), "--out", str(out), "--flow-functions", "theoretical", "extended",
                 "--discharge", "constant", "--max-steps", "2"]) == 0
    doc = json.loads((out / "comparison.json").read_text())
    assert (out / "comparison.csv").read_text().count("\n") == 1 + 2 * 2
    assert "| extended/constant |" in (out / "comparison.md").read_text()
    for png in ("mae_vs_command_A.png", "verification_small_opening.png", "verification_mid_opening.png"):
        assert (out / png).stat().st_size > 1000
    small = {r["model"]: r["mae_Pa"] for r in doc["rows"] if r["opening"] == "small"}
    best = min(small, key=small.get)
    assert doc["verdict"][0].startswith(f"Small openings: {best} fits best")
    assert f"{small[best] / 1e3:.2f} kPa" in doc["verdict"][0]


@pytest.mark.slow
@pytest.mark.parametrize("truth", ["extended", "theoretical"])
def test_extended_wins_small_openings_and_nests_the_theoretical(tmp_path, truth):
    ids = ["orifice_A_charge_5p2", "orifice_A_charge_5p4", "orifice_A_charge_5p6", "orifice_A_charge_6p6",
           "orifice_A_charge_8p0", "orifice_A_charge_10p0", "orifice_B_discharge_5p4", "orifice_B_discharge_8p0"]
    from kneeid.recording import read_recording

    rec = read_recording(_rig_file(tmp_path, truth, ids, 21))
    cmp = compare_flow(rec, default_models(("theoretical", "extended"), ("constant",)), train=list(rec.tests),
                       max_steps=6, log=lambda s: None)
    th, ex = cmp.summary["theoretical/constant"], cmp.summary["extended/constant"]
    if truth == "extended":
        assert th["small"] > 5 * ex["small"]
        assert "agree" in cmp.verdict[1]
    else:
        assert ex["small"] <= 1.05 * th["small"] and ex["medium-large"] <= 1.05 * th["medium-large"]
    assert ex["small"] < 300.0  # the true model fits to the noise floor (~110 Pa MAE)
