"""Fault injection: every bad file of the suite is refused by the CLI with exit status 2 and
one line naming file, test and field; good files pass; inputs are never modified."""

import pytest

from kneeid.faults import build_suite, run_case, run_suite


def test_every_injected_fault_is_handled(tmp_path):
    report = run_suite(tmp_path, log=lambda s: None)
    failed = [r for r in report["results"] if not r["handled"]]
    assert not failed, failed
    assert report["cases"] >= 40
    assert sum(r["expected_status"] == 0 for r in report["results"]) >= 2


@pytest.mark.parametrize("name", ["good recording", "truncated HDF5", "CSV gauge kPa declared absolute"])
def test_faults_through_a_real_process(tmp_path, name):
    case = next(c for c in build_suite(tmp_path) if c.name == name)
    ok, why = run_case(case, in_process=False)
    assert ok, why
