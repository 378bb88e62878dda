"""Property-based hostile input: every generated SWC, mesh, tree file and config ends in a clean outcome.

The cases and the contract are in ``tests/fuzz_cases.py``; ``scripts/fuzz.py`` runs them with a larger budget.
"""

import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings

from fuzz_cases import CLASSES


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_hostile_inputs_end_in_a_result_or_a_one_line_refusal(name):
    strategy, case = CLASSES[name]

    @settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(strategy)
    def check(value):
        with tempfile.TemporaryDirectory() as tmp:
            outcome = case(Path(tmp), value)
        assert outcome.kind in ("ok", "refused"), f"{name}: {outcome.detail}\ninput: {value!r}"[:2000]

    check()
