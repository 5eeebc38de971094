"""Stability on hard cases (csm_ros.bench.stability): finite state, bounded kinetic energy, no crash.

Each case of `CASES` runs on the CPU with its pytest step count (`Case.test_steps`; the 1e5-step
elastic run is 1e4 steps here and 1e5 in ``csm_bench stability``). The energy bound is the
physically argued one of the module docstring (initial energy + released deformation + injected
impulses and driver work + gravity, times a safety factor). Cases that reproduce a known solver
bug are strict xfails with the bug in the reason.
"""

from __future__ import annotations

import pytest

from csm_ros.bench.stability import CASES, PEAK_MARGIN, SAFETY, run_case


def _params():
    out = []
    for case in CASES:
        marks = []
        if case.known_bug:
            marks.append(pytest.mark.xfail(strict=True, reason=case.known_bug))
        out.append(pytest.param(case, id=case.name, marks=marks))
    return out


@pytest.mark.parametrize("case", _params())
def test_stability_case(case):
    r = run_case(case.name, device="cpu", steps=case.test_steps)
    where = f"{case.name}: {r['notes']}"
    assert r["error"] is None, f"{where}: raised {r['error']}"
    assert r["finite"], f"{where}: non-finite positions or velocities at step {r['first_nonfinite_step']}"
    assert r["energy_ok"], (f"{where}: kinetic energy {r['max_kinetic_energy']:.4g} J above the bound "
                            f"{r['energy_bound']:.4g} J (ratio {r['energy_ratio']:.3g} at step {r.get('ratio_step')}, "
                            f"safety factor {SAFETY:g}; terms {r.get('energy_terms')}) or above "
                            f"{PEAK_MARGIN:g}x the observed peak ({r['peak_bound']})")
    assert r["checks_ok"], f"{where}: {r['check_notes']}"
    assert r["expected_warning_seen"], f"{where}: expected a RuntimeWarning containing {case.expect_warning!r}"
    assert not r["unexpected_warnings"], f"{where}: {r['unexpected_warnings']}"
    assert r["passed"]


def test_at_least_twenty_cases():
    assert len(CASES) >= 20
    assert len({c.name for c in CASES}) == len(CASES)
