"""The example scripts of the training-pipeline story run and say what they should (small settings)."""

import re
import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _run(*args: str) -> str:
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_train_example_trains_checkpoints_and_reloads(tmp_path):
    out = _run(str(SCRIPTS / "train_example.py"), "--per-species", "8", "--epochs", "2", "--workers", "1",
               "--out", str(tmp_path))
    assert "reloaded logits equal: True; reloaded samples equal: True" in out
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert (tmp_path / "checkpoint" / "latest").is_file()


def test_fit_tree_keeps_branches_attached_and_lowers_the_loss():
    out = _run(str(SCRIPTS / "fit_tree.py"), "--steps", "30", "--grid", "8", "8", "--max-branches", "8")
    rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+\s", line)]
    first, last = rows[0], rows[-1]
    assert float(last[1]) < float(first[1])  # the parameterised loss falls
    assert max(float(r[2]) for r in rows) < 1e-9  # and no branch leaves its parent
