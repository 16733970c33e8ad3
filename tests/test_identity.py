"""Config identity and the profile's layering: an artifact's config hash is its whole resolved
section (defaults included, EXECUTION fields left out) plus the config schema version; a profile
extends another; `later_iterations` lays settings over iterations l >= 2; a registered variant
named by `kind` replaces the one under it."""

from pathlib import Path

import pytest

from dishctl._base import identity_dump
from dishctl.config import CONFIG_SCHEMA_VERSION, load_run_config
from dishctl.configio import config_hash
from dishctl.errors import ConfigError
from dishctl.store import ArtifactStore
from stages import imitate
from stages._common import make_ctx, prepare

REPO = Path(__file__).resolve().parent.parent
HUMANOID = REPO / "configs" / "humanoid.yaml"


def _imitate_identity(tmp_path, sets=(), iteration=1):
    cfg = load_run_config(HUMANOID, ["run=identity", *sets])
    ctx = make_ctx(imitate.STAGE, cfg, ArtifactStore(tmp_path), iteration, {})
    return prepare(ctx).config


def test_the_identity_is_the_whole_section_with_the_schema_version(tmp_path):
    ident = _imitate_identity(tmp_path)
    assert ident["config_schema"] == CONFIG_SCHEMA_VERSION
    # every field, defaults included, but the EXECUTION ones (a longer run extends the same artifact)
    assert "total_samples" not in ident["imitate"] and "max_wall_s" not in ident["imitate"]
    assert ident["imitate"]["ppo"]["batch_size"] == 4096 and "sync_every_cycles" in ident["env"]
    h = config_hash(ident)
    assert config_hash(_imitate_identity(tmp_path, ["imitate.total_samples=5", "imitate.max_wall_s=60"])) == h
    # a field at its default value is still part of the identity: setting it to the default changes nothing,
    # setting it off the default changes the hash
    assert config_hash(_imitate_identity(tmp_path, ["env.sync_every_cycles=1"])) == h
    assert config_hash(_imitate_identity(tmp_path, ["env.sync_every_cycles=2"])) != h


def test_identity_dump_leaves_out_nested_execution_fields():
    cfg = load_run_config(HUMANOID)
    fit = identity_dump(cfg.fit_latent)
    assert "max_seconds" not in fit and "shard_workers" not in fit and "apiae" in fit
    assert cfg.fit_latent.max_seconds == 4500


def test_later_iterations_lay_settings_over_iteration_two_only():
    cfg = load_run_config(HUMANOID)
    assert cfg.at_iteration(1) is cfg
    two = cfg.at_iteration(2)
    assert two.imitate.total_samples == 1_000_000 and two.fit_latent.lr == 5e-4
    assert cfg.imitate.total_samples == 12_000_000 and cfg.fit_latent.lr == 1e-3
    assert two.fit_latent.objective == cfg.fit_latent.objective  # the rest is the profile's
    with pytest.raises(ConfigError, match="later_iterations.*fit_latent.bogus"):
        load_run_config(HUMANOID, ["later_iterations.fit_latent.bogus=1"])


def test_a_profile_extends_another_and_a_variant_kind_replaces_the_one_under_it(tmp_path):
    paper = load_run_config(REPO / "configs" / "paper.yaml")
    assert paper.fit_latent.objective.kind == "elbo" and paper.fit_latent.apiae.R == 4
    assert paper.imitate.task_weights == [1, 1, 2]  # what it does not state is humanoid.yaml's
    child = tmp_path / "child.yaml"
    child.write_text("extends: loop.yaml\n")
    (tmp_path / "loop.yaml").write_text("extends: child.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_run_config(child)
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"extends: {HUMANOID}\nfit_latent:\n  objective: {{kind: elbo, weight: 3}}\n")
    with pytest.raises(ConfigError, match="objective.elbo.weight"):
        load_run_config(bad)


def test_a_field_added_later_leaves_an_artifact_current_but_a_changed_one_or_a_schema_bump_does_not(tmp_path):
    store = ArtifactStore(tmp_path)
    from dishctl.store import ArtifactKey

    old = {"config_schema": CONFIG_SCHEMA_VERSION, "fit": {"lr": 0.001, "apiae": {"R": 1}}}
    with store.writer(ArtifactKey("r", 1, "toy"), old) as w:
        (w.dir / "x").write_bytes(b"1")
    art = store.get("r/iter-1/toy")
    added = {"config_schema": CONFIG_SCHEMA_VERSION, "fit": {"lr": 0.001, "apiae": {"R": 1, "new": 3}, "more": [1]}}
    assert store.stale_reason(art, old, []) is None and store.stale_reason(art, added, []) is None
    changed = {"config_schema": CONFIG_SCHEMA_VERSION, "fit": {"lr": 0.002, "apiae": {"R": 1}}}
    assert "fit.lr" in store.stale_reason(art, changed, [])
    removed = {"config_schema": CONFIG_SCHEMA_VERSION, "fit": {"apiae": {"R": 1}}}
    assert store.stale_reason(art, removed, []) is not None
    bumped = {**added, "config_schema": CONFIG_SCHEMA_VERSION + 1}
    assert "config_schema" in store.stale_reason(art, bumped, [])
