"""The imitate stage end to end on the toy task: artifact, up-to-date short cut, extension."""

import torch

from dishctl.config import RunConfig
from dishctl.rl.train import read_log
from dishctl.store import ArtifactStore
from stages import imitate
from tests._rl_helpers import toy_config

torch.set_num_threads(1)


def test_imitate_stage_writes_resumable_artifact_and_extends(tmp_path):
    store = ArtifactStore(tmp_path / "artifacts")
    cfg = RunConfig(run="t", seed=3, imitate=toy_config(total_samples=2048))
    res = imitate.run(cfg, store)
    art = res.artifact
    assert art.id == "t/iter-1/imitate" and art.metrics["samples"] == 2048
    assert {"latest.pt", "train_log.csv", "MODEL_CARD.md"} <= set(art.manifest["files"])
    assert not [f for f in art.manifest["files"] if f.startswith("ckpt_")]  # numbered checkpoints dropped
    card = (art.path / "MODEL_CARD.md").read_text()
    assert "# imitate: t/iter-1/imitate" in card and "samples: 2,048" in card and "| 2048 |" in card
    assert imitate.run(cfg, store).up_to_date
    # more samples: the same run continues from its checkpoint instead of starting over
    cfg2 = cfg.model_copy(update={"imitate": toy_config(total_samples=4096)})
    res2 = imitate.run(cfg2, store)
    rows = read_log(res2.artifact.path / "train_log.csv")
    assert res2.artifact.metrics["samples"] == 4096 and [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
    # the commands the policy saw: h = w^T t at iteration 1, so |h| <= 1 and its mean is that of the tasks drawn
    assert all(float(r["h_over1_frac"]) == 0.0 and 0.0 < float(r["h_abs_mean"]) <= 1.0 for r in rows)
    # warm start from the artifact
    cfg3 = cfg.model_copy(update={"run": "u"})
    res3 = imitate.run(cfg3, store, init="t/iter-1/imitate")
    assert res3.artifact.manifest["inputs"][0]["id"] == "t/iter-1/imitate"


def test_imitate_iteration_2_names_the_missing_iteration_1_inputs(tmp_path):
    import pytest

    from dishctl.errors import ArtifactError

    store = ArtifactStore(tmp_path / "artifacts")
    cfg = RunConfig(run="t", seed=3, imitate=toy_config(total_samples=1024))
    with pytest.raises(ArtifactError, match="t/iter-1/imitate"):  # the warm start of iteration 2
        imitate.run(cfg, store, iteration=2)
    imitate.run(cfg, store)
    with pytest.raises(ArtifactError, match="t/iter-1/fit-latent-dish"):  # the planner's model
        imitate.run(cfg, store, iteration=2)


def test_extending_a_frozen_run_needs_force_and_keeps_the_old_one(tmp_path):
    """Asking a finished imitate run for more samples replaces it: a frozen run refuses that without
    --force (it used to pass a force of its own), and with --force extends it, keeping the old one."""
    import pytest

    from dishctl.errors import ArtifactError

    store = ArtifactStore(tmp_path / "artifacts")
    cfg = RunConfig(run="t", seed=3, imitate=toy_config(total_samples=1024))
    imitate.run(cfg, store)
    store.freeze("t")
    manifest = (store.root / "t/iter-1/imitate/manifest.json").read_bytes()
    more = cfg.model_copy(update={"imitate": toy_config(total_samples=2048)})
    for resume in (True, False):
        with pytest.raises(ArtifactError) as exc:
            imitate.run(more, store, resume=resume)
        msg = str(exc.value)
        assert "frozen run 't'" in msg and "t/iter-1/imitate" in msg and "--force" in msg
        assert ("extended from 1024 to 2048 samples" if resume else "from scratch") in msg
    assert (store.root / "t/iter-1/imitate/manifest.json").read_bytes() == manifest
    assert not list(store.root.glob("t/iter-1/.replaced/*"))
    res = imitate.run(more, store, force=True)  # force lifts the freeze; the run is still extended
    rows = read_log(res.artifact.path / "train_log.csv")
    assert res.artifact.metrics["samples"] == 2048 and [int(r["iteration"]) for r in rows] == [1, 2]
    kept = store.root / res.artifact.manifest["extra"]["replaced"]["kept_at"]
    assert (kept / "manifest.json").read_bytes() == manifest
    assert "extended from 1024 to 2048" in res.artifact.manifest["extra"]["replaced"]["why"]


def test_a_finished_imitate_artifact_keeps_latest_only_and_has_a_card(tmp_path, monkeypatch):
    from dishctl.rl import train as train_mod

    seen = []
    orig = train_mod._save

    def spy(out, *a, **k):  # the numbered checkpoints exist while training
        orig(out, *a, **k)
        seen.extend(p.name for p in out.glob("ckpt_*.pt"))

    monkeypatch.setattr(train_mod, "_save", spy)
    store = ArtifactStore(tmp_path / "artifacts")
    cfg = RunConfig(run="c", seed=3, imitate=toy_config(total_samples=3072, checkpoint_every=1))
    art = imitate.run(cfg, store).artifact
    assert "ckpt_000002.pt" in seen
    assert not list(art.path.glob("ckpt_*.pt")) and (art.path / "latest.pt").is_file()
    card = (art.path / "MODEL_CARD.md").read_text()
    assert "iterations: 3" in card and "- made by: `" in card
