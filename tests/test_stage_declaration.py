"""A stage is one declaration: a new module under `stages/` with a `STAGE` becomes a CLI command
(its options included) and a step of the pipeline plan at the place its inputs put it, and its
reruns say why. No simulation: the toy stage only writes a file."""

from __future__ import annotations

import importlib
import sys
import textwrap

import pytest
from typer.testing import CliRunner

import stages
from dishctl.config import RunConfig

TOY = '''
from dishctl.store import ArtifactKey
from stages._common import Need, Option, Prepared, Stage


def _inputs(cfg, l, opts):
    return [Need("rollouts", ArtifactKey(cfg.run, l, "collect-rollouts"), "collect-rollouts", optional=True)]


def _prepare(ctx):
    return Prepared({"seed": ctx.seed, "words": ctx.opts["words"]}, [a for a in ctx.found.values() if a])


def _body(ctx, w):
    (w.dir / "count.txt").write_text(str(len((ctx.opts["words"] or "").split())))
    w.metrics["seed"] = ctx.seed
    return ["counted"]


STAGE = Stage(
    name="toy-count", summary="Count words (a toy stage declared by a test).",
    key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "toy-count"),
    inputs=_inputs, prepare=_prepare, body=_body, seed_name=lambda o: "toy-count",
    options=(Option("words", "--words", "a b c", "Words to count."),),
)
'''


@pytest.fixture
def toy_stage(tmp_path, monkeypatch):
    pkg = tmp_path / "plugins"
    pkg.mkdir()
    (pkg / "toy_count.py").write_text(textwrap.dedent(TOY))
    monkeypatch.setattr(stages, "__path__", [*stages.__path__, str(pkg)])
    import dishctl.cli

    yield importlib.reload(dishctl.cli).app
    sys.modules.pop("stages.toy_count", None)
    importlib.reload(dishctl.cli)


def test_a_declared_stage_is_a_command_and_a_pipeline_step(toy_stage, tmp_path):
    from stages.pipeline import planned_steps

    runner = CliRunner()
    helped = runner.invoke(toy_stage, ["--help"])
    assert helped.exit_code == 0 and "toy-count" in helped.output and "Count words" in helped.output
    assert "--words" in runner.invoke(toy_stage, ["toy-count", "--help"]).output

    root = ["--artifacts", str(tmp_path / "a"), "--run", "t"]
    first = runner.invoke(toy_stage, ["toy-count", *root, "--words", "one two"])
    assert first.exit_code == 0, first.output
    assert "done: t/iter-1/toy-count" in first.output
    assert (tmp_path / "a/t/iter-1/toy-count/count.txt").read_text() == "2"
    assert "up to date: t/iter-1/toy-count" in runner.invoke(toy_stage, ["toy-count", *root, "--words", "one two"]).output
    again = runner.invoke(toy_stage, ["toy-count", *root, "--words", "one two three"])
    assert "reran because its config differs: words:" in again.output.replace("\n", " "), again.output

    # in the plan after what it reads (collect-rollouts of its iteration), once per iteration
    labels = [s[0] for s in planned_steps(RunConfig(iterations=2))]
    for l in (1, 2):
        assert labels.index(f"toy-count (iter {l})") > labels.index(f"collect-rollouts (iter {l})")
    plan = runner.invoke(toy_stage, ["pipeline", *root, "--dry-run", "-L", "2"])
    assert plan.exit_code == 0 and "toy-count (iter 2)" in plan.output, plan.output


def test_a_missing_input_names_the_command_its_declaration_gives(tmp_path):
    """The remedy of a missing artifact is built from the stage declarations (no hand-kept table):
    the variant of fit-latent / navigate is its declared option."""
    from dishctl.errors import ArtifactError
    from dishctl.store import ArtifactStore
    from stages._common import all_stages

    all_stages()
    store = ArtifactStore(tmp_path)
    for aid, cmd in [("r/iter-2/fit-latent-shs", "dishctl fit-latent --run r --iter 2 --model shs"),
                     ("r/iter-1/navigate-cluttered-particle-dish", "dishctl navigate --run r --iter 1 --map cluttered"),
                     ("r/iter-1/collect-rollouts", "dishctl collect-rollouts --run r --iter 1")]:
        with pytest.raises(ArtifactError, match=f"make it with `{cmd}`"):
            store.get(aid)
