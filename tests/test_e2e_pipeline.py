"""The CLI's one-line answer to a stage whose inputs are missing.

The smoke profile's whole loop through the real CLI, with the staged-artifact contract (up to date
on a rerun, a change rerunning what depends on it and nothing upstream, `artifacts verify`, the
report), is `tests/test_iter2_pipeline.py`: one L = 2 run covers the L = 1 loop's stages too.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _dishctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dishctl.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_stage_input_errors_are_one_line(tmp_path):
    base = ["--config", str(REPO / "configs" / "smoke.yaml"), "--run", "empty", "--artifacts", str(tmp_path)]
    res = _dishctl("fit-latent", *base, cwd=REPO)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and "b3Warning" not in ln and "urdfdom" not in ln]
    assert len(lines) == 1 and "not found" in lines[0], res.stderr
