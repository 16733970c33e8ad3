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
