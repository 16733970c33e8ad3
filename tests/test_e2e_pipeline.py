"""End to end: the smoke profile's whole DISH loop through the real CLI on the real humanoid.

Also the staged-artifact contract: a rerun is 'up to date' everywhere; changing one fit-latent field
reruns fit-latent and what depends on it, and nothing upstream.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _dishctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dishctl.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_smoke_pipeline_end_to_end_then_up_to_date(tmp_path):
    root = tmp_path / "art"
    base = ["--config", str(REPO / "configs" / "smoke.yaml"), "--run", "e2e", "--artifacts", str(root)]
    first = _dishctl("pipeline", *base, cwd=REPO)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]

    expected = {"imitate", "collect-rollouts", "fit-latent-dish", "evaluate", "navigate-bugtrap-particle-dish"}
    stage_dirs = {p.name for p in (root / "e2e" / "iter-1").iterdir() if (p / "manifest.json").is_file()}
    assert expected <= stage_dirs, stage_dirs
    manifests = {n: json.loads((root / "e2e" / "iter-1" / n / "manifest.json").read_text()) for n in expected}
    assert manifests["fit-latent-dish"]["inputs"][0]["id"] == "e2e/iter-1/collect-rollouts"
    assert manifests["collect-rollouts"]["inputs"][0]["id"] == "e2e/iter-1/imitate"
    assert manifests["collect-rollouts"]["metrics"]["n_windows"] > 0

    again = _dishctl("pipeline", *base, cwd=REPO)
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.count("up to date") == len(expected), again.stdout[-3000:]

    changed = _dishctl("pipeline", *base, "--set", "fit_latent.lr=0.002", cwd=REPO)
    assert changed.returncode == 0, changed.stderr[-2000:]
    out = changed.stdout
    assert "up to date: e2e/iter-1/imitate" in out and "up to date: e2e/iter-1/collect-rollouts" in out
    assert "done: e2e/iter-1/fit-latent-dish" in out and "done: e2e/iter-1/evaluate" in out

    verify = _dishctl("artifacts", "verify", "--artifacts", str(root), cwd=REPO)
    assert verify.returncode == 0 and "0 corrupt" in verify.stdout


def test_stage_input_errors_are_one_line(tmp_path):
    base = ["--config", str(REPO / "configs" / "smoke.yaml"), "--run", "empty", "--artifacts", str(tmp_path)]
    res = _dishctl("fit-latent", *base, cwd=REPO)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and "b3Warning" not in ln and "urdfdom" not in ln]
    assert len(lines) == 1 and "not found" in lines[0], res.stderr
