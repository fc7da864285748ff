"""Recording format: round trip and every validation rule, each with a bad file."""

import hashlib
import json

import h5py
import numpy as np
import pytest

from kneeid.faults import HDF5_FAULTS, good_recording
from kneeid.recording import RecordingError, read_recording, write_recording


@pytest.fixture
def good_file(tmp_path):
    return write_recording(good_recording(), tmp_path / "good.h5")


def test_round_trip_keeps_every_sample_and_attribute(good_file):
    rec = read_recording(good_file)
    orig = good_recording()
    assert rec.provenance == "synthetic: kneeid.faults.good_recording"
    for tid, t in orig.tests.items():
        for k, v in t.data.items():
            np.testing.assert_array_equal(rec.tests[tid].data[k], v)
        for k, v in t.attrs.items():
            assert rec.tests[tid].attrs[k] == v, k
    assert "extra_temperature" in rec.tests["v1"].data  # optional datasets preserved


def test_write_refuses_to_overwrite_and_is_atomic(good_file, tmp_path):
    digest = hashlib.sha256(good_file.read_bytes()).hexdigest()
    with pytest.raises(FileExistsError):
        write_recording(good_recording(), good_file)
    assert hashlib.sha256(good_file.read_bytes()).hexdigest() == digest
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def mutate(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)
    return path


def _expect(path, *words):
    with pytest.raises(RecordingError) as e:
        read_recording(path)
    msg = str(e.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize("case", sorted(HDF5_FAULTS))
def test_each_validation_rule_refuses_a_bad_file(good_file, case):
    fn, words = HDF5_FAULTS[case]
    _expect(mutate(good_file, fn), *words)


def test_truncated_and_corrupted_files(good_file, tmp_path):
    data = good_file.read_bytes()
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(data[: len(data) // 3])
    _expect(trunc, "HDF5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file at all" * 10)
    _expect(junk, "HDF5")
    _expect(tmp_path / "missing.h5", "not found")


def test_nan_policies_drop_and_interpolate(good_file):
    mutate(good_file, lambda f: f["tests/c1/p_A"].__setitem__(slice(7, 9), np.nan))
    rec = read_recording(good_file, nan_policy="drop")
    assert len(rec.tests["c1"]) == 998
    rec = read_recording(good_file, nan_policy="interpolate")
    assert np.all(np.isfinite(rec.tests["c1"].data["p_A"]))
    assert any("interpolated 2" in n for n in rec.attrs["notes"])


def test_reading_never_modifies_the_input(good_file):
    before = hashlib.sha256(good_file.read_bytes()).hexdigest()
    read_recording(good_file)
    assert hashlib.sha256(good_file.read_bytes()).hexdigest() == before
