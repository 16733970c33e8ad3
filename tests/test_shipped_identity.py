"""The shipped reference policy and evaluations stay up to date with the profile and the commands in
artifacts/reference/README.md: a config setting added later is hashed only when set off the value
the artifacts behaved as (`dishctl.configio.drop_at_defaults`), so adding it does not turn them stale."""

from pathlib import Path

import pytest

from dishctl.config import load_run_config
from dishctl.configio import config_hash
from dishctl.store import ArtifactStore
from stages import evaluate, imitate, navigate
from stages._common import make_ctx, prepare, status
from tests._shipped import recorded_command

REPO = Path(__file__).resolve().parent.parent


def _assert_current(stage, iteration: int, aid: str):
    """The shipped artifact `aid` hashes as its recorded command configures it and is up to date with its
    inputs as they are shipped (status finds it, not a reason to rerun); returns (manifest, --set values, options)."""
    store = ArtifactStore(REPO / "artifacts")
    manifest = store.get(aid, check=False).manifest
    sets, opts = recorded_command(manifest)
    cfg = load_run_config(REPO / "configs" / "humanoid.yaml", [f"run={aid.split('/')[0]}", *sets])
    ctx = make_ctx(stage.STAGE, cfg, store, iteration, opts)
    prep = prepare(ctx)
    assert config_hash(prep.config) == manifest["config_hash"]
    found, why = status(ctx, prep)
    assert why is None and found is not None and found.id == aid, why
    return manifest, sets, opts


#: the reference's policy of iteration 2 and its two trajectory-following artifacts
CASES = [(imitate, 2, "reference/iter-2/imitate"), (evaluate, 1, "reference/iter-1/evaluate"),
         (evaluate, 2, "reference/iter-2/evaluate")]


def _hash(stage, iteration, sets, opts=None):
    store = ArtifactStore(REPO / "artifacts")
    cfg = load_run_config(REPO / "configs" / "humanoid.yaml", ["run=reference", *sets])
    return config_hash(prepare(make_ctx(stage.STAGE, cfg, store, iteration, opts or {})).config)


@pytest.mark.parametrize("stage, iteration, aid", CASES, ids=[c[2] for c in CASES])
def test_the_shipped_artifact_is_current_and_a_new_setting_hashes_only_when_set(stage, iteration, aid):
    manifest, sets, opts = _assert_current(stage, iteration, aid)
    h = manifest["config_hash"]
    key = "command_planner.planner" if stage is imitate else "evaluate.planner"
    assert _hash(stage, iteration, [*sets, f"{key}.select=mean"], opts) == h
    assert _hash(stage, iteration, [*sets, f"{key}.select=mode"], opts) != h
    if stage is imitate:  # trained with the reference's own iteration-1 model commanding h
        assert "reference/iter-1/fit-latent-dish" in [i["id"] for i in manifest["inputs"]]


NAV = [(1, "bugtrap", "particle", "dish"), (1, "bugtrap", "greedy", "shs"), (1, "cluttered", "particle", "shs"),
       (2, "bugtrap", "particle", "dish"), (2, "cluttered", "particle", "dish")]


@pytest.mark.parametrize("iteration, map_name, planner, model", NAV, ids=[f"iter-{c[0]}/{'-'.join(c[1:])}" for c in NAV])
def test_the_shipped_navigation_is_current_and_a_running_start_hashes_only_when_set(iteration, map_name, planner, model):
    aid = f"reference/iter-{iteration}/navigate-{map_name}-{planner}-{model}"
    shipped = ArtifactStore(REPO / "artifacts").get(aid, check=False).manifest["config_hash"]
    opts = {"map_name": map_name, "planner": planner, "model": model}
    sets = ["navigate.episodes=10"]
    assert _hash(navigate, iteration, sets, opts) == shipped
    assert _hash(navigate, iteration, [*sets, "navigate.lead_in_s=0.0"], opts) == shipped
    assert _hash(navigate, iteration, [*sets, "navigate.lead_in_s=1.0"], opts) != shipped
    assert _hash(navigate, iteration, [*sets, "navigate.goal_distance=euclidean", "navigate.route_margin=0.0"], opts) == shipped
    assert _hash(navigate, iteration, [*sets, "navigate.goal_distance=geodesic"], opts) != shipped


def test_the_geodesic_goal_distance_is_an_artifact_beside_the_paper_s_reward():
    cfg = load_run_config(REPO / "configs" / "humanoid.yaml", ["run=reference"])
    opts = {"map_name": "cluttered", "planner": "particle", "model": "dish", "video": False}
    assert navigate._key(cfg, 2, opts).id == "reference/iter-2/navigate-cluttered-particle-dish"
    geo = load_run_config(REPO / "configs" / "humanoid.yaml", ["run=reference", "navigate.goal_distance=geodesic"])
    assert navigate._key(geo, 2, opts).id == "reference/iter-2/navigate-cluttered-particle-dish-geodesic"


#: the run plref (iteration 2 remade on the path-loss DISH model): its policy and its trajectory following
#: stay up to date, inputs and all, under the commands their manifests record
PLREF = [(imitate, "plref/iter-2/imitate"), (evaluate, "plref/iter-2/evaluate")]


@pytest.mark.parametrize("stage, aid", PLREF, ids=[c[1] for c in PLREF])
def test_the_shipped_plref_iteration_2_is_current_under_its_recorded_command(stage, aid):
    manifest, _, _ = _assert_current(stage, 2, aid)
    # the policy was trained with plref's own iteration-1 model commanding h in its workers
    if stage is imitate:
        assert [i["id"] for i in manifest["inputs"]] == ["reference/iter-1/imitate", "plref/iter-1/fit-latent-dish"]
