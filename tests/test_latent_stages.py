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
    # the planner-style quality numbers: 3 s episodes reach the 1 s horizon, not the 5 s one
    assert fa.metrics["root_err_1s"] > 0 and fa.metrics["root_err_1s_n"] >= 1 and "root_err_5s" not in fa.metrics
    assert fa.metrics["floor_root_err_1s"] >= 0 and "held_elbo_first_pass" in fa.metrics
    card = (fa.path / "MODEL_CARD.md").read_text()
    assert "open-loop root-position error after 1 s" in card and "at R = 1" in card
    model = load_model(fa.file("model.pt"), expect_kind="dish")
    assert model.n_x == 90 and model.meta.root_motion_index == [0, 2, 4]
    assert fit_stage.run(cfg, store, iteration=1, model="dish").up_to_date

    shs = fit_stage.run(cfg, store, iteration=1, model="shs").artifact
    assert shs.id == "t/iter-1/fit-latent-shs"
    assert load_model(shs.file("model.pt")).kind == "shs"
    json.dumps(shs.metrics)
    # every model kind is judged on the same held-out episodes
    assert shs.manifest["extra"]["held_out_episodes"] == fa.manifest["extra"]["held_out_episodes"]


def test_fit_latent_needs_the_iterations_rollouts(run_cfg):
    import stages.fit_latent as fit_stage

    cfg, store = run_cfg
    with pytest.raises(ArtifactError, match="iter-2/collect-rollouts"):
        fit_stage.run(cfg, store, iteration=2, model="dish")


def test_fit_latent_warm_starts_from_the_previous_iteration(run_cfg):
    import stages.fit_latent as fit_stage

    cfg, store = run_cfg
    prev = store.get("t/iter-1/fit-latent-dish")
    res = fit_stage.run(cfg, store, iteration=2, model="dish", rollouts="t/iter-1/collect-rollouts").artifact
    assert [i["id"] for i in res.manifest["inputs"]] == ["t/iter-1/collect-rollouts", prev.id]
    assert res.metrics["warm_start"] == prev.id and res.manifest["extra"]["warm_start"] == prev.id
    assert "warm start from `t/iter-1/fit-latent-dish`" in (res.path / "MODEL_CARD.md").read_text()
    # no iteration-1 sas' model to start from: a clear error, and the way out
    with pytest.raises(ArtifactError, match="warm_start=false"):
        fit_stage.run(cfg, store, iteration=2, model="sas", rollouts="t/iter-1/collect-rollouts")
    cold = cfg.model_copy(update={"fit_latent": cfg.fit_latent.model_copy(update={"warm_start": False})})
    sas = fit_stage.run(cold, store, iteration=2, model="sas", rollouts="t/iter-1/collect-rollouts").artifact
    assert "warm_start" not in sas.metrics and len(sas.manifest["inputs"]) == 1


def test_fit_latent_writes_tensorboard_scalars_per_epoch(run_cfg):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg, store = run_cfg
    art = store.get("t/iter-1/fit-latent-dish")
    assert any(name.startswith("tb/events.out.tfevents.") for name in art.manifest["files"])
    acc = EventAccumulator(str(art.path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss", "held/elbo", "held/recon_rms", "perf/windows_per_s", "schedule/lr"} <= tags
    assert [e.step for e in acc.Scalars("held/elbo")] == [1, 2]  # one point per epoch, as in curve.csv


def test_fit_latent_refuses_a_warm_start_from_another_feature_set(run_cfg):
    import stages.collect_rollouts as collect_stage
    import stages.fit_latent as fit_stage
    from dishctl.errors import DataError

    cfg, store = run_cfg
    step = cfg.model_copy(update={"collect": cfg.collect.model_copy(update={"feature_set": "vel90_step"})})
    collect_stage.run(step, store, iteration=3, policy="deepmimic:humanoid3d_walk")
    prev = store.get("t/iter-1/fit-latent-dish")
    with pytest.raises(DataError, match="feature set 'vel90_step'"):
        fit_stage.run(step, store, iteration=3, model="dish", init=prev.id)
