"""Virtual rig: determinism, provenance, hidden effects, and the thesis's qualitative results
on the bundled default dataset."""

import json
from pathlib import Path

import numpy as np
import pytest

from kneeid.protocols import Protocol, dynamic_protocols
from kneeid.recording import read_recording
from kneeid.rig import EFFECTS, VirtualRig
from kneeid.signals import constant_velocity_windows

DEFAULT = Path(__file__).resolve().parents[1] / "data" / "default.h5"

SHORT_FREE = Protocol("free_short", "free_rod", "cylinder_free",
                      {"type": "sine", "amplitude": 0.62, "offset": 5.1, "frequency": 2.0}, 1.0, "A",
                      (4e5, 4.56e5, 0.0), 2)
LEAK_VESSEL = Protocol("vessel_leak", "orifice_charge", "vessel",
                       {"type": "square", "amplitude": 1.2, "offset": 6.8, "frequency": 1 / 1.5, "duty": 0.2}, 1.5, "A",
                       (1e5, 1e5, 0.0), 1)
SHORT_VESSEL = Protocol("vessel_short", "orifice_charge", "vessel",
                        {"type": "square", "amplitude": 3.0, "offset": 3.0, "frequency": 1.0, "duty": 0.5}, 1.0, "A",
                        (1e5, 1e5, 0.0), 1)


def test_rig_is_deterministic_and_says_synthetic():
    a = VirtualRig(seed=5).record([SHORT_VESSEL])
    b = VirtualRig(seed=5).record([SHORT_VESSEL])
    c = VirtualRig(seed=6).record([SHORT_VESSEL])
    np.testing.assert_array_equal(a.tests["vessel_short"].data["p_vessel"], b.tests["vessel_short"].data["p_vessel"])
    assert not np.array_equal(a.tests["vessel_short"].data["p_vessel"], c.tests["vessel_short"].data["p_vessel"])
    assert a.provenance.startswith("synthetic:")
    assert '"seed": 5' in a.provenance


def test_acquisition_quantises_to_16_bits():
    rec = VirtualRig(seed=1).record([SHORT_VESSEL])
    p = rec.tests["vessel_short"].data["p_vessel"]
    lsb = 1e5 * 20.0 / 2**16
    steps = np.unique(np.round(np.diff(np.unique(p)) / lsb, 6))
    assert np.allclose(steps, np.round(steps))


@pytest.mark.parametrize("effect", sorted(EFFECTS))
def test_each_hidden_effect_changes_the_recording_and_is_recorded(effect):
    proto = {"valve_leakage": LEAK_VESSEL, "valve_null_offset": SHORT_VESSEL,
             "supply_pressure_droop": SHORT_VESSEL}.get(effect, SHORT_FREE)
    base = VirtualRig(seed=3, noise_scale=0.0).record([proto])
    rig = VirtualRig(effects={effect: {}}, seed=3, noise_scale=0.0)
    hid = rig.record([proto])
    assert effect in json.loads(hid.attrs["hidden_effects"])
    assert effect in hid.provenance
    diffs = {k: float(np.max(np.abs(hid.tests[proto.test_id].data[k] - v)))
             for k, v in base.tests[proto.test_id].data.items() if k in ("p_vessel", "p_A", "p_B", "x")}
    scale = {"p_vessel": 500.0, "p_A": 500.0, "p_B": 500.0, "x": 5e-5}
    assert any(d > scale[k] for k, d in diffs.items()), diffs


@pytest.mark.parametrize("rate", [1000.0, 200.0])
def test_noise_std_is_the_recorded_noise(rate):
    """The noisy recording minus the noise-free one (same seed, same draws) is offset plus
    noise; its spread must be what ``noise_std`` says, after the block average too."""
    noisy = VirtualRig(seed=8).record([SHORT_VESSEL], output_rate_hz=rate).tests["vessel_short"].data
    clean = VirtualRig(seed=8, noise_scale=0.0).record([SHORT_VESSEL], output_rate_hz=rate).tests["vessel_short"].data
    rig = VirtualRig(seed=8)
    for sig in ("p_vessel", "p_supply"):
        d = noisy[sig] - clean[sig]
        assert np.std(d) == pytest.approx(rig.noise_std(sig, rate), rel=0.15), sig
    assert rig.noise_std("F", 200.0) == pytest.approx(np.sqrt((1.0 + (20 / 2**16 * 500) ** 2 / 12) / 5), rel=1e-12)
    with pytest.raises(ValueError, match="no sensor records 'u'"):
        rig.noise_std("u")


def test_unknown_effect_is_refused():
    with pytest.raises(ValueError, match="unknown effects"):
        VirtualRig(effects={"gremlins": {}})


needs_default = pytest.mark.skipif(not DEFAULT.exists(), reason="bundled dataset missing")


@pytest.fixture(scope="module")
def default():
    return read_recording(DEFAULT)


@needs_default
def test_default_dataset_is_synthetic_and_complete(default):
    assert default.provenance.startswith("synthetic:")
    kinds = [t.kind for t in default.tests.values()]
    assert kinds.count("friction") == 20
    assert kinds.count("orifice_charge") + kinds.count("orifice_discharge") == 104


@needs_default
def test_small_openings_level_below_supply(default):
    small = default.tests["orifice_A_charge_5p2"]
    big = default.tests["orifice_A_charge_8p0"]
    charging = lambda t: t.data["p_vessel"][t.data["u"] > 5.01]
    assert charging(small).max() < 0.9 * np.median(small.data["p_supply"])
    assert charging(big).max() > 0.99 * np.median(big.data["p_supply"])


@needs_default
def test_friction_test_velocities_rise_through_table_H1(default):
    speeds = []
    for k in range(1, 21):
        t = default.tests[f"friction_{k:02d}"]
        w = constant_velocity_windows(t.data["t"], t.data["x"])
        speeds.append(np.mean([abs(x["velocity"]) for x in w]) if w else 0.0)
    ranks = np.argsort(np.argsort(speeds))
    rho = np.corrcoef(ranks, np.arange(20))[0, 1]
    assert rho > 0.8, speeds
    assert speeds[-1] > 3 * speeds[0]


@needs_default
def test_free_rod_sine_meets_table_3_4_mid_stroke(default):
    t = default.tests["free_rod_sine_2Hz"]
    x = t.data["x"][t.data["t"] > 1.0]
    v = np.gradient(x, t.data["t"][t.data["t"] > 1.0])
    assert np.ptp(x) >= 5.17e-3
    assert np.percentile(np.abs(v), 99) >= 0.053
    assert np.max(np.abs(x)) < 0.06
