"""Importers: rig logs to recording files. Source files are only ever read.

* :func:`import_zillen` -- the real seal-friction recordings of Zillen, Vallery and Smit
  (TU Delft 2021, CC0): gauge bar to absolute Pa, mm to m (centred on mid-stroke, sign
  flipped so that x grows as the chamber expands), ms to s,
  first 15 samples dropped as the authors do; ``cylinder_driven`` tests.
* :func:`import_labview` -- the thesis rig's LabVIEW tab-separated logs of sensor voltages,
  converted with a TOML calibration (volts -> SI, gauge sensors -> absolute).
* :func:`import_csv` -- CSV with a header of dataset names and units, ``p_A[bar_g]``.
"""

import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np

from .gas import P_ATM
from .recording import Recording, RecordingError, Test, validate_test

#: Unit -> (factor to SI, additive offset after scaling). ``_g`` marks gauge pressure.
UNIT_CONVERSIONS = {
    "s": (1.0, 0.0), "ms": (1e-3, 0.0), "V": (1.0, 0.0), "N": (1.0, 0.0), "kN": (1e3, 0.0),
    "m": (1.0, 0.0), "mm": (1e-3, 0.0), "Pa": (1.0, 0.0), "kPa": (1e3, 0.0), "bar": (1e5, 0.0),
    "MPa": (1e6, 0.0), "Pa_g": (1.0, P_ATM), "kPa_g": (1e3, P_ATM), "bar_g": (1e5, P_ATM),
}
ZILLEN_PISTON_AREA = math.pi * 0.025**2 / 4
ZILLEN_DROP = 15
#: ``<seal>_<p>bar`` file stems: the seal and its nominal gauge pressure (3, 2.5 or 2p5 bar).
ZILLEN_NAME = re.compile(r"^(.+)_(\d+(?:[.p]\d+)?)bar$")


def _convert(path, values, unit, field):
    if unit not in UNIT_CONVERSIONS:
        raise RecordingError(path, f"unknown unit {unit!r}; known: {sorted(UNIT_CONVERSIONS)}", field=field)
    k, off = UNIT_CONVERSIONS[unit]
    return np.asarray(values, dtype=float) * k + off


def import_zillen(paths) -> Recording:
    """Import ``<seal>_<p>bar.csv`` files (whitespace-separated, no header: time ms, laser V,
    pressure V, force V, position mm, chamber pressure bar gauge, rod force N). ``p`` is the
    nominal gauge pressure in bar, whole or decimal (``2.5`` or ``2p5``; test id ``..._2p5bar``)."""
    tests = {}
    for path in map(Path, paths):
        m = ZILLEN_NAME.match(path.stem)
        if not m:
            raise RecordingError(path, "file name must be <seal>_<p>bar.csv (p in bar gauge: 3, 2.5 or 2p5)")
        p_bar = float(m.group(2).replace("p", "."))
        try:
            raw = np.loadtxt(path)
        except ValueError as e:
            raise RecordingError(path, f"not a whitespace-separated numeric table: {e}") from None
        if raw.ndim != 2 or raw.shape[1] < 7:
            raise RecordingError(path, f"expected 7 columns, found {raw.shape[-1] if raw.ndim == 2 else 1}")
        raw = raw[ZILLEN_DROP:]
        t = (raw[:, 0] - raw[0, 0]) * 1e-3
        x_mm = raw[:, 4]
        # The laser position grows as the rod is pushed in (the force above p A is positive
        # then: friction opposes compression), so x (positive when the chamber expands) is
        # minus the laser position, centred on mid-stroke.
        x = -(x_mm - 0.5 * (x_mm.max() + x_mm.min())) * 1e-3
        tid = f"zillen_{re.sub(r'[^A-Za-z0-9]', '', m.group(1))}_{m.group(2).replace('.', 'p')}bar"
        attrs = {"kind": "driven_friction", "configuration": "cylinder_driven",
                 "signal": {"type": "samples"}, "sample_rate_hz": float(1.0 / np.median(np.diff(t))),
                 "piston_area_m2": ZILLEN_PISTON_AREA, "rod_area_m2": 0.0, "stroke_m": 0.06,
                 "seal": m.group(1), "nominal_pressure_bar_gauge": p_bar, "source_file": path.name}
        data = {"t": t, "x": x, "p_A": raw[:, 5] * 1e5 + P_ATM, "F": raw[:, 6]}
        tests[tid] = Test(tid, attrs, data)
    return Recording(tests=tests, rig="Zillen et al. (2021) seal friction rig, 25 mm bore, externally driven",
                     provenance="measured: E. Zillen, H. Vallery, G. Smit, TU Delft (2021), CC0 1.0; "
                                "imported by kneeid.importers.import_zillen (first 15 samples dropped, "
                                "gauge bar -> absolute Pa, mm -> m centred on mid-stroke)")


def _load_attrs(attrs_path, path):
    if attrs_path is None:
        raise RecordingError(path, "test attributes are needed (--attrs JSON: kind, configuration, ...)")
    try:
        spec = json.loads(Path(attrs_path).read_text())
    except FileNotFoundError:
        raise RecordingError(attrs_path, "attributes file not found") from None
    except json.JSONDecodeError as e:
        raise RecordingError(attrs_path, f"attributes file is not valid JSON: {e}") from None
    if not isinstance(spec, dict):
        raise RecordingError(attrs_path, "attributes file must hold a JSON object")
    if "defaults" not in spec and "tests" not in spec:
        spec = {"defaults": spec}  # a flat object: the same attributes for every file
    per_file = spec.get("tests", {})
    attrs = dict(spec.get("defaults", {}))
    attrs.update(per_file.get(Path(path).name, per_file.get(Path(path).stem, {})))
    return attrs


def import_csv(paths, attrs_path) -> Recording:
    """CSV with a header row of ``name[unit]`` columns (unit optional when already SI)."""
    tests = {}
    for path in map(Path, paths):
        with open(path, newline="") as f:
            header = f.readline().strip().split(",")
        try:
            values = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as e:
            raise RecordingError(path, f"not a numeric CSV table after the header: {e}") from None
        data = {}
        for j, col in enumerate(header):
            m = re.match(r"^\s*([A-Za-z_]+)\s*(?:\[(.+)\])?\s*$", col)
            if not m:
                raise RecordingError(path, f"cannot parse column header {col!r}", field=col)
            name, unit = m.group(1), m.group(2)
            from .recording import UNITS

            unit = unit or UNITS.get(name, "")
            data[name] = _convert(path, values[:, j], unit, name) if unit else values[:, j]
        attrs = _load_attrs(attrs_path, path)
        tid = attrs.pop("test_id", path.stem)
        tests[tid] = Test(tid, attrs, data)
        validate_test(path, tests[tid])  # errors name the source file, not the output
    return Recording(tests=tests, rig="imported CSV", provenance=f"measured: CSV files {[Path(p).name for p in paths]}, "
                     "imported by kneeid.importers.import_csv")


def import_labview(paths, calibration_path, attrs_path) -> Recording:
    """LabVIEW tab-separated logs of sensor voltages with a TOML calibration::

        [columns]            # column order of the log
        order = ["t", "u", "p_supply", "p_A", "p_B", "x"]
        skip_rows = 1        # header lines
        time_unit = "s"
        [sensors.p_A]        # SI = gain * volts + offset (then + P_atm if gauge)
        gain = 1e5
        offset = 0.0
        gauge = true
    """
    if calibration_path is None:
        raise RecordingError(paths[0], "a sensor calibration (--calibration TOML) is needed for LabVIEW logs")
    cal = tomllib.loads(Path(calibration_path).read_text())
    order = cal["columns"]["order"]
    skip = int(cal["columns"].get("skip_rows", 0))
    time_unit = cal["columns"].get("time_unit", "s")
    tests = {}
    for path in map(Path, paths):
        try:
            raw = np.loadtxt(path, delimiter="\t", skiprows=skip, ndmin=2)
        except ValueError as e:
            raise RecordingError(path, f"not a tab-separated numeric log: {e}") from None
        if raw.shape[1] < len(order):
            raise RecordingError(path, f"{raw.shape[1]} columns, calibration names {len(order)}")
        data = {}
        for j, name in enumerate(order):
            col = raw[:, j]
            if name == "t":
                data["t"] = _convert(path, col, time_unit, "t")
            elif name == "u":
                data["u"] = col
            elif name in cal.get("sensors", {}):
                s = cal["sensors"][name]
                data[name] = s.get("gain", 1.0) * col + s.get("offset", 0.0) + (P_ATM if s.get("gauge", False) else 0.0)
            else:
                raise RecordingError(calibration_path, "no calibration for this column", field=name)
        attrs = _load_attrs(attrs_path, path)
        tid = attrs.pop("test_id", path.stem)
        tests[tid] = Test(tid, attrs, data)
        validate_test(path, tests[tid])
    return Recording(tests=tests, rig="imported LabVIEW logs",
                     provenance=f"measured: LabVIEW logs {[p.name for p in map(Path, paths)]}, calibration "
                                f"{Path(calibration_path).name}; imported by kneeid.importers.import_labview")
