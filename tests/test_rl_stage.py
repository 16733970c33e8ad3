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
    assert {"latest.pt", "train_log.csv"} <= set(art.manifest["files"])
    assert imitate.run(cfg, store).up_to_date
    # more samples: the same run continues from its checkpoint instead of starting over
    cfg2 = cfg.model_copy(update={"imitate": toy_config(total_samples=4096)})
    res2 = imitate.run(cfg2, store)
    rows = read_log(res2.artifact.path / "train_log.csv")
    assert res2.artifact.metrics["samples"] == 4096 and [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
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
