"""`dishctl demo` and navigate's --model-artifact: another run's policy and internal model read by id
as inputs, recorded in the manifest, and never written (the shipped reference above all)."""

import hashlib
import json
import os
from pathlib import Path

import pytest
import torch

from dishctl.config import RunConfig, load_run_config
from dishctl.errors import ArtifactError
from dishctl.latent.apiae import DishModel
from dishctl.latent.config import APIAEConfig
from dishctl.latent.io import ModelMeta
from dishctl.planning.config import ControllerConfig, NavigateConfig, PlannerConfig
from dishctl.sim.features import n_features, root_motion_index, root_motion_sign
from dishctl.store import ArtifactKey, ArtifactStore
from stages import demo
from stages import navigate as navigate_stage

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "artifacts" / "reference"
POLICY = "deepmimic:humanoid3d_walk"
META = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())


def snapshot(root: Path, skip: frozenset[Path] = frozenset()) -> dict[str, tuple[str, int, int]]:
    """(sha256, bytes, mtime in ns) of every file under `root`, and every folder: any write shows.
    skip: folders left out (a run being made in place by someone else, not by the code under test)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if any(p == s or s in p.parents for s in skip):
            continue
        st = p.stat()
        out[str(p.relative_to(root))] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_size, st.st_mtime_ns) \
            if p.is_file() else ("dir", 0, 0)
    return out


def short_map(tmp_path: Path) -> Path:
    """The bug trap with a 1 s time limit: the whole episode takes seconds."""
    short = tmp_path / "short.yaml"
    short.write_text((REPO / "configs/maps/bugtrap.yaml").read_text()
                     .replace("time_limit: 40.0", "time_limit: 1.0").replace("name: bugtrap", "name: short"))
    return short


def test_model_artifact_of_another_run_is_an_input_read_only(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    with store.writer(ArtifactKey("other", 1, "fit-latent", "dish"), {"fake": "dish"}, seed=0) as w:
        m = DishModel(APIAEConfig(), META, seed=0)
        m.x_mean[m.rm_index[0]] = 0.9  # walking forward
        m.save(w.dir / "model.pt")
    other = w.artifact
    assert other is not None
    before = snapshot(tmp_path / "a" / "other")
    nv = NavigateConfig(planner=PlannerConfig(n_particles=64, horizon=20, n_infer=16, u_bound=1.5, n_paths_kept=4),
                        controller=ControllerConfig(replan_hz=4.0))
    cfg = RunConfig(run="t", artifact_root=tmp_path / "a", navigate=nv)
    opts = {"map_name": str(short_map(tmp_path)), "planner": "greedy", "policy": POLICY}
    with pytest.raises(ArtifactError, match="t/iter-1/fit-latent-dish"):  # run t has no model of its own
        navigate_stage.run(cfg, store, **opts)

    res = navigate_stage.run(cfg, store, model_artifact=other.id, **opts)
    assert res.artifact.id == "t/iter-1/navigate-short-greedy-dish"
    assert res.artifact.manifest["inputs"] == [{"id": "other/iter-1/fit-latent-dish", "stage": "fit-latent", "digest": other.digest}]
    assert snapshot(tmp_path / "a" / "other") == before
    assert navigate_stage.run(cfg, store, model_artifact=other.id, **opts).up_to_date
    with pytest.raises(ArtifactError, match="expected 'fit-latent'"):
        navigate_stage.run(cfg, store, model_artifact=res.artifact.id, **opts)


@pytest.mark.skipif(not (REFERENCE / "iter-2" / "imitate").is_dir(), reason="the shipped reference is not in this tree")
def test_demo_plans_with_the_shipped_reference_and_changes_none_of_it(tmp_path):
    root = tmp_path / "a"
    root.mkdir()
    os.symlink(REFERENCE, root / "reference")  # the real files, read where they are
    # a pipeline remaking the reference in place (its .partial-* and .replaced/ folders, which never ship) is
    # left out as it stands now; any other write, a new .partial-* folder included, shows
    busy = frozenset(p for p in REFERENCE.glob("iter-*/.*") if p.is_dir())
    before = snapshot(REFERENCE, busy)
    cfg = load_run_config(REPO / "configs/humanoid.yaml", [f"artifact_root={root}"])
    res = demo.run(cfg, ArtifactStore(root), map_name=str(short_map(tmp_path)))

    art = res.artifact
    assert art.id == "demo/iter-2/navigate-short-particle-dish" and art.path == root / "demo/iter-2/navigate-short-particle-dish"
    # the DISH+ pair the reference's own bug-trap navigation read, an older config schema and all
    ref_nav = json.loads((REFERENCE / "iter-2/navigate-bugtrap-particle-dish/manifest.json").read_text())
    assert art.manifest["inputs"] == ref_nav["inputs"]
    assert [i["id"] for i in art.manifest["inputs"]] == ["reference/iter-2/imitate", "reference/iter-2/fit-latent-dish"]
    # its one episode is the reference's episode 0, which escaped the trap there
    assert art.manifest["seed"] == ref_nav["seed"]
    assert json.loads((art.path / "metrics.json").read_text())["episodes"][0]["seed"] == ref_nav["seed"]
    assert (art.path / "navigate.png").is_file() and f"plot: {art.path / 'navigate.png'}" in res.summary["lines"]
    assert snapshot(REFERENCE, busy) == before


def test_demo_falls_back_to_iteration_1_of_the_reference(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    with pytest.raises(ArtifactError, match="neither iter-2 nor iter-1"):
        demo.reference_iteration(store)
    for it, stage, variant in ((1, "imitate", None), (1, "fit-latent", "dish"), (2, "imitate", None)):
        with store.writer(ArtifactKey("reference", it, stage, variant), {"fake": stage}, seed=0) as w:
            (w.dir / "x.txt").write_text("x")
    assert demo.reference_iteration(store) == 1  # iteration 2 has a policy but no model


def test_demo_without_the_reference_is_one_line(tmp_path):
    from typer.testing import CliRunner

    from dishctl.cli import app

    (tmp_path / "a").mkdir()
    result = CliRunner().invoke(app, ["demo", "--artifacts", str(tmp_path / "a"), "--no-video"])
    lines = [ln for ln in (result.stderr or result.output).splitlines() if ln.strip() and not ln.startswith(">>")]
    assert result.exit_code == 2 and len(lines) == 1 and "neither iter-2 nor iter-1" in lines[0], result.output
