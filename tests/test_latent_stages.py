"""The collect-rollouts and fit-latent stages end to end on the real humanoid (tiny settings)."""

from __future__ import annotations

import json

import pytest

from dishctl.config import RunConfig
from dishctl.errors import ArtifactError
from dishctl.latent.io import load_model
from dishctl.store import ArtifactStore


@pytest.fixture(scope="module")
def run_cfg(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    cfg = RunConfig.model_validate({
        "run": "t", "artifact_root": str(root), "seed": 1,
        "collect": {"episodes": 2, "episode_seconds": 3.0, "workers": 1},
        "fit_latent": {"epochs": 2, "batch_size": 8, "eval_every": 1, "eval_windows": 16, "num_threads": 1,
                       "apiae": {"L": 8}, "plot_rollouts": 2, "plot_seconds": 1.0, "holdout_fraction": 0.5},
    })
    return cfg, ArtifactStore(root)


def test_collect_then_fit_writes_linked_artifacts(run_cfg):
    import stages.collect_rollouts as collect_stage
    import stages.fit_latent as fit_stage

    cfg, store = run_cfg
    res = collect_stage.run(cfg, store, iteration=1, policy="deepmimic:humanoid3d_walk")
    art = res.artifact
    assert art.id == "t/iter-1/collect-rollouts" and art.metrics["n_episodes"] == 2
    assert "rollouts.h5" in art.manifest["files"]
    again = collect_stage.run(cfg, store, iteration=1, policy="deepmimic:humanoid3d_walk")
    assert again.up_to_date

    fit = fit_stage.run(cfg, store, iteration=1, model="dish")
    fa = fit.artifact
    assert fa.id == "t/iter-1/fit-latent-dish"
    assert [i["id"] for i in fa.manifest["inputs"]] == [art.id]
    assert fa.manifest["extra"]["rollouts"] == art.id and fa.manifest["extra"]["feature_set"] == "vel90"
    for name in ("model.pt", "curve.csv", "curve.png", "latent.png", "rollouts.png", "train_state.pt", "MODEL_CARD.md"):
        assert name in fa.manifest["files"], name
    assert "held_elbo" in fa.metrics and "held_recon_rms" in fa.metrics and fa.metrics["epochs"] == 2
    model = load_model(fa.file("model.pt"), expect_kind="dish")
    assert model.n_x == 90 and model.meta.root_motion_index == [0, 2, 4]
    assert fit_stage.run(cfg, store, iteration=1, model="dish").up_to_date

    shs = fit_stage.run(cfg, store, iteration=1, model="shs").artifact
    assert shs.id == "t/iter-1/fit-latent-shs"
    assert load_model(shs.file("model.pt")).kind == "shs"
    json.dumps(shs.metrics)


def test_fit_latent_needs_the_iterations_rollouts(run_cfg):
    import stages.fit_latent as fit_stage

    cfg, store = run_cfg
    with pytest.raises(ArtifactError, match="iter-2/collect-rollouts"):
        fit_stage.run(cfg, store, iteration=2, model="dish")
