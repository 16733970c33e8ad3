"""End to end through the CLI: the smoke profile's L = 2 DISH loop (Algorithm 2) on the real
humanoid, resumed as 'up to date', an iteration-1 change rerunning exactly what depends on it in
both iterations, and an iteration-2-only change planned (`--dry-run`) to rerun iteration 2 only.
The same run carries the staged-artifact contract of the L = 1 loop (`make demo`'s pipeline): its
stages planned on these artifacts, `artifacts verify`, and `dishctl report` reading every table."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
STAGES = [(1, "imitate"), (1, "collect-rollouts"), (1, "fit-latent-dish"), (1, "navigate-bugtrap-particle-dish"),
          (2, "imitate"), (2, "collect-rollouts"),
          (2, "fit-latent-dish"), (2, "evaluate"), (2, "navigate-bugtrap-particle-dish")]


def _dishctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dishctl.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=900)


def test_pipeline_L2_end_to_end_up_to_date_and_reruns_what_depends_on_an_iteration_1_change(tmp_path):
    root = tmp_path / "art"
    base = ["pipeline", "--config", str(REPO / "configs" / "smoke.yaml"), "--run", "e2e", "--artifacts", str(root), "-L", "2"]
    first = _dishctl(*base)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for l, stage in STAGES:
        assert (root / "e2e" / f"iter-{l}" / stage / "manifest.json").is_file(), (l, stage)
    # pybullet's C-level output (urdfdom warnings, the build banner) is captured in every stage
    noise = [ln for ln in (first.stdout + first.stderr).splitlines()
             if "b3Warning" in ln or "urdfdom" in ln or "pybullet build time" in ln]
    assert not noise, noise[:3]
    fit1 = json.loads((root / "e2e/iter-1/fit-latent-dish/manifest.json").read_text())
    col1 = json.loads((root / "e2e/iter-1/collect-rollouts/manifest.json").read_text())
    assert fit1["inputs"][0]["id"] == "e2e/iter-1/collect-rollouts"
    assert col1["inputs"][0]["id"] == "e2e/iter-1/imitate" and col1["metrics"]["n_windows"] > 0

    # iteration 2 trained from iteration 1: warm start and the planner's model are its inputs
    im2 = json.loads((root / "e2e/iter-2/imitate/manifest.json").read_text())
    assert [i["id"] for i in im2["inputs"]] == ["e2e/iter-1/imitate", "e2e/iter-1/fit-latent-dish"]
    assert im2["extra"]["commands"]["source"] == "planner" and im2["metrics"]["plan_share_of_sampling"] > 0
    col2 = json.loads((root / "e2e/iter-2/collect-rollouts/manifest.json").read_text())
    assert col2["inputs"][0]["id"] == "e2e/iter-2/imitate"
    # Table Comp1 with DISH (L = 1) and DISH+ (L = 2) side by side, next to the paper's values
    ev = json.loads((root / "e2e/iter-2/evaluate/manifest.json").read_text())
    assert set(ev["metrics"]["comp1"]) == {"dish/iter-1", "dish/iter-2"}
    assert ev["metrics"]["comp1"]["dish/iter-2"]["paper_ref_true"] == 0.1452
    assert {i["id"] for i in ev["inputs"]} == {"e2e/iter-1/imitate", "e2e/iter-1/fit-latent-dish",
                                              "e2e/iter-2/imitate", "e2e/iter-2/fit-latent-dish"}
    rows = list(csv.DictReader(open(root / "e2e/iter-2/evaluate/comp1.csv")))
    assert [(r["model"], r["iteration"]) for r in rows] == [("dish", "1"), ("dish", "2")]
    assert rows[0]["paper_plan_ref"] == "0.1576"

    again = _dishctl(*base)
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.count("up to date") == len(STAGES), again.stdout[-3000:]
    # the L = 1 loop on the same artifacts: its first four stages are these (navigation runs at every
    # iteration), its evaluate at iteration 1 is still to run; every step has an estimated time
    l1 = _dishctl(*base[:-2], "--dry-run")
    assert l1.returncode == 0, l1.stderr[-2000:]
    assert l1.stdout.count("up to date") == 4 and l1.stdout.count("run:") == 1, l1.stdout[-3000:]
    assert "total" in l1.stdout and " min" in l1.stdout

    verify = _dishctl("artifacts", "verify", "--artifacts", str(root))
    assert verify.returncode == 0 and "0 corrupt" in verify.stdout

    # the report reads every table from these artifacts and names each one's lineage
    rep = _dishctl("report", "--run", "e2e", "--artifacts", str(root))
    assert rep.returncode == 0, rep.stderr[-2000:]
    md = (root / "e2e" / "report" / "report.md").read_text()
    comp1 = json.loads((root / "e2e/iter-2/evaluate/metrics.json").read_text())["comp1"]
    for name, it, paper in (("DISH", 1, "0.158"), ("DISH+", 2, "0.151")):  # the paper's plan-ref beside ours
        dish = next(r for r in comp1 if r["model"] == "dish" and int(r["iteration"]) == it)
        row = next(ln for ln in md.splitlines() if ln.startswith(f"| {name} |"))
        assert f"| {dish['episodes']} | {dish['falls']} |" in row and f"{dish['plan_ref']:.3f}" in row, row
        assert paper in row, row
    # both readings of plan-true: the whole plan, and only each plan's executed segment
    seg = md.split("### plan-ref and plan-true: whole plan / executed segment / paper")[1]
    dish2 = next(r for r in comp1 if r["model"] == "dish" and int(r["iteration"]) == 2)
    row = next(ln for ln in seg.splitlines() if ln.startswith("| DISH+ |")).split(" | ")
    # plan-ref in both readings, then plan-true ('F' where the row fell), each beside the paper's value
    assert row[1].startswith(f"{dish2['plan_ref']:.3f}") and f"/ {dish2['plan_ref_seg']:.3f}" in row[1], row
    true_cells = ("F", "F") if dish2["fell"] else (f"{dish2['plan_true']:.3f}", f"{dish2['plan_true_seg']:.3f}")
    assert row[2].startswith(true_cells[0]) and f"/ {true_cells[1]}" in row[2] and row[2].endswith("0.111"), row
    assert "`e2e/iter-2/navigate-bugtrap-particle-dish`" in md and "## 5. Lineage" in md
    assert "`dishctl pipeline --config" in md  # the command recorded in the manifests
    figs = [ln.split("](")[1].rstrip(")") for ln in md.splitlines() if ln.startswith("![")]
    assert figs and all((root / "e2e" / "report" / f).is_file() for f in figs)  # linked in place
    away = _dishctl("report", "--run", "e2e", "--artifacts", str(root), "--out", str(tmp_path / "rep"))
    assert away.returncode == 0, away.stderr[-2000:]
    figs = [ln.split("](")[1].rstrip(")") for ln in (tmp_path / "rep" / "report.md").read_text().splitlines()
            if ln.startswith("![")]
    assert figs and all(f.startswith("fig/") and (tmp_path / "rep" / f).is_file() for f in figs)  # copied
    missing = _dishctl("report", "--run", "nope", "--artifacts", str(root))
    assert missing.returncode != 0 and "run 'nope' has no finished artifacts" in missing.stderr

    # an iteration-1 field: collect-rollouts (1) and everything downstream of it in both iterations
    changed = _dishctl(*base, "--set", "collect.episodes=5")
    assert changed.returncode == 0, changed.stderr[-2000:]
    out = changed.stdout
    assert "up to date: e2e/iter-1/imitate" in out
    for l, stage in STAGES[1:]:
        assert f"done: e2e/iter-{l}/{stage}" in out, (l, stage, out[-3000:])
    assert out.count("up to date") == 1

    # an iteration-2-only field (the planner commanding h inside imitate at l >= 2): iteration 1
    # untouched. The plan (`--dry-run`: the same staleness check `run_stage` makes, before it runs a
    # step) is enough here; the rerun above showed the plan is what runs.
    finished = {(l, st): json.loads((root / "e2e" / f"iter-{l}" / st / "manifest.json").read_text())["finished"] for l, st in STAGES}
    planner = _dishctl(*base, "--set", "collect.episodes=5", "--set", "command_planner.replan_hz=2.0", "--dry-run")
    assert planner.returncode == 0, planner.stderr[-2000:]
    out = planner.stdout
    assert out.count("up to date") == 4 and out.count("run:") == len(STAGES) - 4, out[-3000:]
    assert "command_planner" in out  # the first iteration-2 step names the changed key
    assert finished == {(l, st): json.loads((root / "e2e" / f"iter-{l}" / st / "manifest.json").read_text())["finished"]
                        for l, st in STAGES}  # nothing ran
