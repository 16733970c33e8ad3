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
    # pybullet's C-level output (urdfdom warnings, the build banner) is captured in every stage
    noise = [ln for ln in (first.stdout + first.stderr).splitlines()
             if "b3Warning" in ln or "urdfdom" in ln or "pybullet build time" in ln]
    assert not noise, noise[:3]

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

    # the report reads every table from these artifacts and names each one's lineage
    rep = _dishctl("report", "--run", "e2e", "--artifacts", str(root), cwd=REPO)
    assert rep.returncode == 0, rep.stderr[-2000:]
    md = (root / "e2e" / "report" / "report.md").read_text()
    comp1 = json.loads((root / "e2e" / "iter-1" / "evaluate" / "metrics.json").read_text())["comp1"]
    dish = next(r for r in comp1 if r["model"] == "dish")
    row = next(ln for ln in md.splitlines() if ln.startswith("| DISH |"))
    assert f"| {dish['episodes']} | {dish['falls']} |" in row and f"{dish['plan_ref']:.3f}" in row
    assert "0.158" in row  # the paper's DISH plan-ref beside ours
    assert "`e2e/iter-1/navigate-bugtrap-particle-dish`" in md and "## 5. Lineage" in md
    assert "`dishctl pipeline --config" in md  # the command recorded in the manifests
    figs = [ln.split("](")[1].rstrip(")") for ln in md.splitlines() if ln.startswith("![")]
    assert figs and all((root / "e2e" / "report" / f).is_file() for f in figs)  # linked in place
    away = _dishctl("report", "--run", "e2e", "--artifacts", str(root), "--out", str(tmp_path / "rep"), cwd=REPO)
    assert away.returncode == 0, away.stderr[-2000:]
    figs = [ln.split("](")[1].rstrip(")") for ln in (tmp_path / "rep" / "report.md").read_text().splitlines()
            if ln.startswith("![")]
    assert figs and all(f.startswith("fig/") and (tmp_path / "rep" / f).is_file() for f in figs)  # copied
    missing = _dishctl("report", "--run", "nope", "--artifacts", str(root), cwd=REPO)
    assert missing.returncode != 0 and "run 'nope' has no finished artifacts" in missing.stderr


def test_stage_input_errors_are_one_line(tmp_path):
    base = ["--config", str(REPO / "configs" / "smoke.yaml"), "--run", "empty", "--artifacts", str(tmp_path)]
    res = _dishctl("fit-latent", *base, cwd=REPO)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and "b3Warning" not in ln and "urdfdom" not in ln]
    assert len(lines) == 1 and "not found" in lines[0], res.stderr
