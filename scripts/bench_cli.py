"""Command-line benchmark: seconds and peak memory of ``treegen geodesic``, ``render`` and ``sample``.

For trees of about 100 branches (broadleaf, capped) and 2,000 branches
(conifer, capped), each command runs in a fresh process, as a user runs it;
its peak is the resident set of that process. Prints one table:

- ``geodesic``: two trees, 7 steps, rendered and with ``--no-render``; the
  drawing's cost is the difference, set against the registration's own
  seconds (from the JSON). Targets (issue 17): rendered, the 2,000-branch
  geodesic peaks under 3 GiB and its drawing costs less than its registration;
- ``render``: a grid of 4 trees;
- ``sample``: 100 trees (10 of 2,000 branches) from a model fitted on a few
  trees of that size (the fit is not timed), with meshes and the preview,
  and with ``--no-render --no-meshes`` (the tree files alone).

Usage: python scripts/bench_cli.py [--sizes 100 2000] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPECIES = {100: ("broadleaf", 100, 8, 100), 2000: ("conifer", 2000, 4, 10)}  # species, cap, trees fitted, sampled
GEODESIC_MEMORY_GIB = 3.0


# runs the command line in this process and prints its own peak resident set (KiB) as stderr's last line
_LAUNCHER = ("import resource, sys\nfrom treegen.cli import main\nrc = main(sys.argv[1:])\n"
             "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\nsys.exit(rc)")


def run(args: list[str]) -> tuple[float, float, str]:
    """``(seconds, peak GiB, stdout)`` of ``treegen ARGS`` in a fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _LAUNCHER, *args], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    lines = proc.stderr.strip().splitlines()
    if proc.returncode != 0:
        raise SystemExit(f"treegen {' '.join(args)} failed: {lines[-2] if len(lines) > 1 else proc.returncode}")
    return seconds, int(lines[-1]) / 2**20, proc.stdout


def _config(path: Path, species: str, cap: int, n: int, out: Path) -> Path:
    """A fit config like configs/*.yaml for ``n`` trees of ``species`` (one Karcher iteration: the fit is not timed)."""
    import yaml

    config = {
        "data": {"species": species, "n": n, "seed": 0, "max_branches": cap},
        "grid": [32, 32],
        "weights": {"lambda_m": 1.0, "lambda_p": 1.0, "lambda_s": 1.0},
        "registration": {"rotation": "upright", "strategy": "auto", "reparam": False},
        "karcher": {"iterations": 1, "tol": 0.001, "min_support": 0.1},
        "model": {"n_components": 0.99, "truncation": 3.0, "min_branch_fraction": 0.05, "presence": "sampled"},
        "samples": 8, "seed": 0, "output": str(out), "backend": {"name": "inprocess", "workers": None},
    }
    path.write_text(yaml.safe_dump(config))
    return path


def bench(size: int, work: Path) -> list[tuple]:
    species, cap, fitted, sampled = SPECIES[size]
    folder = work / f"{species}_{size}"
    folder.mkdir(parents=True, exist_ok=True)
    _, _, out = run(["generate", "--species", species, "-n", "8", "--max-branches", str(cap), "--out",
                     str(folder / "trees"), "--json"])
    info = json.loads(out)
    files, branches = info["files"], info["branches"]
    a, b = sorted(range(len(files)), key=lambda i: -branches[i])[:2]  # the two largest
    rows = []
    s, peak, out = run(["geodesic", files[a], files[b], "--out", str(folder / "geodesic"), "--json"])
    registration = json.loads(out)["seconds"]
    s_plain, peak_plain, _ = run(["geodesic", files[a], files[b], "--out", str(folder / "geodesic_plain"),
                                  "--no-render", "--json"])
    what = f"{branches[a]}/{branches[b]} branches, 7 steps"
    drawing = s - s_plain
    ok = "-"
    if size >= 2000:
        ok = "yes" if peak < GEODESIC_MEMORY_GIB and drawing < registration else "NO"
    rows.append(("geodesic", what + ", rendered", s, peak, f"registration {registration:.1f} s, drawing {drawing:.1f} s",
                 ok))
    rows.append(("geodesic", what + ", --no-render", s_plain, peak_plain, "", "-"))
    _, _, out = run(["generate", "--species", species, "-n", "4", "--seed", "1", "--max-branches", str(cap), "--out",
                     str(folder / "four"), "--json"])
    import treegen  # (the four files into one, for one render call)

    grid = treegen.save(folder / "four.npz", treegen.TreeBatch.cat([treegen.load(f) for f in json.loads(out)["files"]]))
    s, peak, _ = run(["render", str(grid), "--out", str(folder / "four.png")])
    rows.append(("render", f"4 trees of {', '.join(map(str, json.loads(out)['branches']))} branches", s, peak, "", "-"))
    run(["fit", "--config", str(_config(folder / "fit.yaml", species, cap, fitted, folder / "run")), "--no-render"])
    for label, extra in (("with meshes and preview", []), ("--no-render --no-meshes", ["--no-render", "--no-meshes"])):
        s, peak, _ = run(["sample", "--model", str(folder / "run"), "-n", str(sampled), "--out", str(folder / "samples"),
                          *extra])
        rows.append(("sample", f"{sampled} trees, {label}", s, peak, f"{sampled / s:.1f} trees/s end to end", "-"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 2000], choices=sorted(SPECIES))
    ap.add_argument("--work", type=Path, default=None, help="folder for the files (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        print(f"{'command':<10}{'what':<44}{'seconds':>9}{'peak GiB':>10}  {'notes':<40}{'ok':>4}")
        for size in args.sizes:
            for command, what, s, peak, notes, ok in bench(size, work):
                print(f"{command:<10}{what:<44}{s:>9.1f}{peak:>10.2f}  {notes:<40}{ok:>4}", flush=True)


if __name__ == "__main__":
    main()
