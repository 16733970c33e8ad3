"""TensorBoard scalars of `imitate` and `fit-latent` (the optional `tensorboard` extra): beside the
CSV log, announced when the run starts; without the extra, one line and the same artifact."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from dishctl.cli import app
from dishctl.tblog import ScalarLog

runner = CliRunner()
TOY = {"run": "tb", "imitate": {"env_kind": "toy", "total_samples": 2048, "checkpoint_every": 1, "seed": 3,
                                "network": {"actor_hidden": [16], "critic_hidden": [16]},
                                "ppo": {"batch_size": 1024, "minibatch_size": 256},
                                "sampler": {"backend": "inline", "n_workers": 1, "envs_per_worker": 4}}}


def _scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def _imitate(tmp_path: Path):
    cfg = tmp_path / "toy.yaml"
    cfg.write_text(yaml.safe_dump(TOY))
    return runner.invoke(app, ["imitate", "--config", str(cfg), "--artifacts", str(tmp_path / "a")])


def test_imitate_scalars_beside_the_csv_and_announced_at_the_start(tmp_path):
    pytest.importorskip("tensorboard")
    res = _imitate(tmp_path)
    assert res.exit_code == 0, res.output
    text = res.output
    art = tmp_path / "a" / "tb" / "iter-1" / "imitate"
    assert f"TensorBoard scalars: {tmp_path / 'a' / 'tb' / 'iter-1' / '.partial-imitate' / 'tb'}" in text
    assert text.index("TensorBoard scalars") < text.index("done: tb/iter-1/imitate")
    assert f"tensorboard --logdir {tmp_path / 'a' / 'tb'}" in text
    sc = _scalars(art / "tb")
    with open(art / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["samples"]) for r in rows]
    assert [s for s, _ in sc["charts/reward_per_step"]] == steps == [1024, 2048]
    for (_, v), r in zip(sc["losses/critic_loss"], rows):
        assert v == pytest.approx(float(r["critic_loss"]), rel=1e-6)
    assert {"perf/samples_per_s", "losses/approx_kl", "schedule/exp_noise", "charts/return_t0"} <= set(sc)
    import json

    files = json.loads((art / "manifest.json").read_text())["files"]
    assert any(name.startswith("tb/events.out.tfevents.") for name in files)  # hashed like every payload


def test_without_the_extra_one_line_and_the_same_artifact(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails as without the package
    res = _imitate(tmp_path)
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.output.splitlines() if "TensorBoard" in ln]
    assert len(notes) == 1 and "off" in notes[0] and "dishctl[tensorboard]" in notes[0], res.output
    art = tmp_path / "a" / "tb" / "iter-1" / "imitate"
    assert (art / "train_log.csv").is_file() and not (art / "tb").exists()


def test_a_resumed_run_drops_the_scalars_past_its_checkpoint(tmp_path):
    """A killed run wrote steps 1..4 but checkpointed at 2: the resumed run's steps 3, 4 replace them."""
    pytest.importorskip("tensorboard")
    with ScalarLog(tmp_path, "epoch", [("held", ("held_",))], strip_prefix=True) as log:
        for e in (1, 2, 3, 4):
            log({"epoch": e, "held_elbo": -float(e), "lr": 0.1})
    with ScalarLog(tmp_path, "epoch", [("held", ("held_",))], strip_prefix=True) as log:
        for e in (3, 4):
            log({"epoch": e, "held_elbo": 10.0 * e, "lr": float("nan")})  # non-finite numbers are skipped
    sc = _scalars(tmp_path)
    assert sc["held/elbo"] == [(1, -1.0), (2, -2.0), (3, 30.0), (4, 40.0)]
    assert [s for s, _ in sc["charts/lr"]] == [1, 2]
