"""Signal tools: cyclic averaging, smoothing, derivatives, phases, constant-velocity windows."""

import numpy as np
import pytest

from kneeid.signals import (charge_discharge_phases, constant_velocity_windows, cyclic_average, decimate,
                            derivative, moving_average)


def test_cyclic_average_reduces_noise_by_sqrt_cycles(rng):
    t = np.arange(0, 11.0, 1e-3)
    y = np.sin(2 * np.pi * t) + 0.1 * rng.standard_normal(len(t))
    tc, avg, n = cyclic_average(t, y, 1.0)
    assert n == 11
    err = avg - np.sin(2 * np.pi * tc)
    assert np.std(err) == pytest.approx(0.1 / np.sqrt(11), rel=0.15)


def test_moving_average_and_derivative():
    t = np.linspace(0, 1, 1001)
    y = 3.0 * t
    np.testing.assert_allclose(moving_average(y, 11)[10:-10], y[10:-10], atol=1e-12)
    np.testing.assert_allclose(derivative(t, y, 5)[10:-10], 3.0, rtol=1e-9)


def test_charge_discharge_phases_follow_channel():
    u = np.r_[np.full(10, 8.0), np.full(10, 2.0)]
    assert [p[2] for p in charge_discharge_phases(u, "A")] == ["charge", "discharge"]
    assert [p[2] for p in charge_discharge_phases(u, "B")] == ["discharge", "charge"]


def test_constant_velocity_windows_find_mid_stroke_motion():
    t = np.arange(0, 10, 1e-3)
    x = np.clip(-0.08 + 0.05 * t, -0.08, 0.08)
    w = constant_velocity_windows(t, x)
    assert len(w) == 1
    assert w[0]["velocity"] == pytest.approx(0.05, rel=1e-3)
    assert w[0]["linear_fit_mae"] < 1e-6


def test_decimate_block_averages():
    t = np.arange(10.0)
    tt, d = decimate(t, {"y": t * 2}, 5)
    np.testing.assert_allclose(tt, [2.0, 7.0])
    np.testing.assert_allclose(d["y"], [4.0, 14.0])


def _periodic_test(tid, signal, cycles, fs, seconds):
    from kneeid.recording import Test

    t = 0.5 / fs + np.arange(int(round(seconds * fs))) / fs  # block-centre times, as decimated records
    u = np.where(np.mod(t * signal["frequency"], 1.0) < 0.5, 8.0, 2.0)
    return Test(tid, {"kind": "orifice_charge", "configuration": "vessel", "channel": "A", "signal": signal,
                      "sample_rate_hz": fs, "control_rate_hz": 100.0, "cycles": cycles,
                      "vessel_volume_m3": 4.0e-4},
                {"t": t, "u": u, "p_supply": np.full(len(t), 7e5), "p_vessel": 1e5 + 1e3 * u})


def test_first_cycles_cuts_multi_cycle_tests_to_whole_cycles_covering_5_s(tmp_path):
    from kneeid.recording import Recording, write_recording
    from kneeid.signals import cycles_used, first_cycles, read_cycles

    slow = _periodic_test("slow", {"type": "square", "frequency": 0.2}, 11, 200.0, 55.0)
    fast = _periodic_test("fast", {"type": "sine", "frequency": 2.0}, 11, 1000.0, 5.5)
    one = _periodic_test("one", {"type": "square", "frequency": 0.2}, 1, 200.0, 5.0)
    rec = Recording({"slow": slow, "fast": fast, "one": one}, provenance="synthetic: test")
    cut, notes = first_cycles(rec)
    assert sorted(notes) == ["fast", "slow"]
    # 0.2 Hz: one cycle is 5 s, 1000 samples at 200 Hz; 2 Hz: ten cycles cover 5 s.
    assert len(cut.tests["slow"]) == 1000 and cut.tests["slow"].attrs["cycles_used"] == 1
    assert len(cut.tests["fast"]) == 5000 and cut.tests["fast"].attrs["cycles_used"] == 10
    assert cut.tests["one"] is one
    assert cycles_used(cut) == {"slow": 1, "fast": 10} and cycles_used(rec) == {}
    np.testing.assert_array_equal(cut.tests["slow"].data["p_vessel"], slow.data["p_vessel"][:1000])
    assert len(slow) == 11000 and "cycles_used" not in slow.attrs  # the input is not modified
    assert cut.tests["slow"].attrs["cycles"] == 11
    assert "first_cycles" in cut.provenance and "first_cycles" not in rec.provenance
    two, _ = first_cycles(rec, cycles=3)
    assert len(two.tests["slow"]) == 3000
    with pytest.raises(ValueError, match="at least 1"):
        first_cycles(rec, cycles=0)
    path = write_recording(rec, tmp_path / "rec.h5")
    lines = []
    assert len(read_cycles(path, 1, log=lines.append).tests["slow"]) == 1000
    assert len(lines) == 1 and "2 multi-cycle tests" in lines[0]
    assert len(read_cycles(path, 0, log=lines.append).tests["slow"]) == 11000 and len(lines) == 1


def test_wavelet_denoise_leaves_noise_flat_and_keeps_what_stands_out(rng):
    from kneeid.signals import wavelet_denoise

    sigma, n = 200.0, 1600
    t = np.arange(n) / 200.0
    flat = 7e5 + sigma * rng.standard_normal(n)
    est = wavelet_denoise(flat)
    # Noise alone: flat but for the coarsest level's average (over ~N/2 samples) ...
    assert np.ptp(est) < 0.25 * sigma
    assert abs(np.mean(est) - 7e5) < 3 * sigma / np.sqrt(n)
    # ... where a moving average over 3 samples keeps peaks of about +-2 sigma / sqrt(3).
    assert np.ptp(moving_average(flat, 3)) > 3 * sigma
    # A 2-sigma step of 0.5 s (a sag) and a slow 1.5 kPa ripple stand out and are kept.
    sag = np.where((t > 2.0) & (t < 2.5), -2 * sigma, 0.0)
    ripple = 1.5e3 * np.sin(2 * np.pi * 0.13 * t + 1.0)
    for truth in (7e5 + sag, 7e5 + ripple):
        est = wavelet_denoise(truth + sigma * rng.standard_normal(n))
        assert np.sqrt(np.mean((est - truth) ** 2)) < 0.3 * sigma
    est = wavelet_denoise(7e5 + sag + sigma * rng.standard_normal(n))
    assert np.mean(est[(t > 2.1) & (t < 2.4)]) - 7e5 == pytest.approx(-2 * sigma, abs=0.3 * sigma)
    # Exact reconstruction when nothing is below the threshold (sigma = 0), and idempotent.
    np.testing.assert_allclose(wavelet_denoise(flat, sigma=0.0), flat, rtol=0, atol=1e-8)
    np.testing.assert_allclose(wavelet_denoise(est), est, rtol=0, atol=0.05 * sigma)


def test_normal_tail_quantile_matches_scipy():
    from scipy.stats import norm

    from kneeid.signals import _normal_tail_quantile

    for p in (0.025, 1e-3, 3e-7, 1e-12):
        assert _normal_tail_quantile(p) == pytest.approx(norm.isf(p), rel=1e-12)
