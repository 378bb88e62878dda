"""Hostile-input fuzzing with a larger budget than the test suite: prints the outcome table by input class.

Runs the case classes of ``tests/fuzz_cases.py`` (SWC files, OBJ meshes, tree files, configs), each through
``treegen``'s command line (or the config reader), and counts each outcome: ``ok`` (a result that loads back),
``refused`` (exit 2, one line naming the input, nothing written) and ``crash`` (anything else, which the
contract forbids; the first few are printed with their input). Exit status 1 when any case crashed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from hypothesis import HealthCheck, given, seed, settings  # noqa: E402

from fuzz_cases import CLASSES  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--examples", type=int, default=300, help="cases per input class (default 300)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    warnings.simplefilter("ignore")  # the importers' warnings are part of ok outcomes
    rows, crashes = [], []
    for name, (strategy, case) in CLASSES.items():
        counts = Counter()
        t0 = time.perf_counter()

        @seed(args.seed)  # one reproducible run per seed
        @settings(max_examples=args.examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(strategy)
        def explore(value):
            with tempfile.TemporaryDirectory() as tmp:
                outcome = case(Path(tmp), value)
            counts[outcome.kind] += 1
            if outcome.kind == "crash" and len(crashes) < 10:
                crashes.append((name, outcome.detail, repr(value)[:300]))

        explore()
        rows.append((name, sum(counts.values()), counts["ok"], counts["refused"], counts["crash"],
                     time.perf_counter() - t0))
    print(f"{'input class':<18}{'cases':>7}{'ok':>7}{'refused':>9}{'crash':>7}{'seconds':>9}")
    for name, n, ok, refused, crash, seconds in rows:
        print(f"{name:<18}{n:>7}{ok:>7}{refused:>9}{crash:>7}{seconds:>9.1f}")
    total = [sum(r[i] for r in rows) for i in range(1, 5)]
    print(f"{'all':<18}{total[0]:>7}{total[1]:>7}{total[2]:>9}{total[3]:>7}")
    for name, detail, value in crashes:
        print(f"\ncrash in {name}: {detail}\n  input: {value}")
    return 1 if total[3] else 0


if __name__ == "__main__":
    sys.exit(main())
