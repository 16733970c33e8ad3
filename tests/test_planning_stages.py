"""The evaluate / navigate stages: bad input fails before any simulation; a short end-to-end run
on the physics humanoid (DeepMimic walk policy, randomly initialised DISH model) writes the
tables, plots and metrics."""

import csv
import json
from pathlib import Path

import pytest
import torch

from dishctl.config import RunConfig, load_run_config
from dishctl.errors import ArtifactError, ConfigError
from dishctl.latent.apiae import DishModel
from dishctl.latent.baselines import SASModel
from dishctl.latent.config import APIAEConfig, BaselineConfig
from dishctl.latent.io import ModelMeta
from dishctl.planning.config import ControllerConfig, EvaluateConfig, NavigateConfig, PlannerConfig
from dishctl.planning.workers import HumanoidSetup
from dishctl.sim.features import n_features, root_motion_index, root_motion_sign
from dishctl.store import ArtifactKey, ArtifactStore
from stages import evaluate as evaluate_stage
from stages import navigate as navigate_stage

torch.set_num_threads(1)
POLICY = "deepmimic:humanoid3d_walk"
META = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
SMALL = PlannerConfig(n_particles=64, horizon=20, n_infer=16, u_bound=1.5, n_paths_kept=4)


def put_model(store, model, kind, run="t", iteration=1):
    with store.writer(ArtifactKey(run, iteration, "fit-latent", kind), {"fake": kind}, seed=0) as w:
        model.save(w.dir / "model.pt")
    return w.artifact


def dish():
    m = DishModel(APIAEConfig(), META, seed=0)
    m.x_mean[m.rm_index[0]] = 0.9  # walking forward
    return m


def config(tmp_path, **kw):
    return RunConfig(run="t", artifact_root=tmp_path / "a", **kw)


@pytest.fixture
def no_sim(monkeypatch):
    """Fail the test if a stage starts a simulation."""

    def boom(*a, **k):
        raise AssertionError("simulation started before the inputs were validated")

    monkeypatch.setattr(HumanoidSetup, "build", boom)


def test_bad_map_is_rejected_before_simulation(tmp_path, no_sim):
    store = ArtifactStore(tmp_path / "a")
    put_model(store, dish(), "dish")
    bad = tmp_path / "overlap.yaml"
    bad.write_text("bounds: {x_min: -5, x_max: 5, y_min: -5, y_max: 5}\nstart: {x: 0, y: 0}\ngoal: {x: 3, y: 0}\n"
                   "obstacles:\n  - {type: cylinder, center: [0.2, 0], radius: 0.5}\n")
    with pytest.raises(ConfigError, match="overlap.yaml: start"):
        navigate_stage.run(config(tmp_path), store, map_name=str(bad), policy=POLICY)
    with pytest.raises(ConfigError, match="no_such_map"):
        navigate_stage.run(config(tmp_path), store, map_name="no_such_map", policy=POLICY)


def test_model_artifact_of_the_wrong_kind_is_rejected_before_simulation(tmp_path, no_sim):
    store = ArtifactStore(tmp_path / "a")
    # a sas' model filed under fit-latent-dish
    put_model(store, SASModel(BaselineConfig(), META), "dish")
    with pytest.raises(ArtifactError, match="'sas' model, expected 'dish'"):
        navigate_stage.run(config(tmp_path), store, map_name="bugtrap", policy=POLICY)
    with pytest.raises(ArtifactError, match="'sas' model, expected 'dish'"):
        evaluate_stage.run(config(tmp_path), store, policy=POLICY)


def test_missing_artifacts_are_clear_errors(tmp_path, no_sim):
    store = ArtifactStore(tmp_path / "a")
    with pytest.raises(ArtifactError, match="fit-latent-zaz"):
        navigate_stage.run(config(tmp_path), store, map_name="bugtrap", model="zaz", policy=POLICY)
    with pytest.raises(ArtifactError, match="none of the models"):
        evaluate_stage.run(config(tmp_path), store, policy=POLICY)
    with pytest.raises(ArtifactError, match="imitate"):
        evaluate_stage.run(config(tmp_path), store)  # no imitate artifact for the run


def test_evaluate_stage_end_to_end(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    put_model(store, dish(), "dish")
    ev = EvaluateConfig(models=["dish", "shs"], tasks=["left", "right"], episodes=1, episode_s=1.5, planner=SMALL)
    cfg = config(tmp_path, evaluate=ev)
    res = evaluate_stage.run(cfg, store, policy=POLICY)
    art = res.artifact
    assert art.id == "t/iter-1/evaluate"
    assert {"comp1.csv", "comp2.csv", "metrics.json", "paths_dish_iter1_left.png", "paths_dish_iter1_right.png"} <= set(art.manifest["files"])
    m = json.loads((art.path / "metrics.json").read_text())
    assert [r["model"] for r in m["comp1"]] == ["dish"] and "shs/iter-1" in m["skipped"]
    assert {(r["model"], r["task"]) for r in m["comp2"]} == {("dish", "left"), ("dish", "right")}
    ep = m["episodes"][0]
    assert ep["n_plans"] == 2 and ep["plan_ref"] > 0 and ep["recon"] > 0  # 1 Hz over 1.5 s
    assert "dish/iter-1" in art.metrics["comp1"] and art.metrics["comp1"]["dish/iter-1"]["paper_plan_ref"] == 0.1576
    assert evaluate_stage.run(cfg, store, policy=POLICY).up_to_date


def test_navigate_stage_end_to_end(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    put_model(store, dish(), "dish")
    short = tmp_path / "short.yaml"
    short.write_text((Path(__file__).parents[1] / "configs/maps/bugtrap.yaml").read_text()
                     .replace("time_limit: 40.0", "time_limit: 1.0").replace("name: bugtrap", "name: short"))
    nv = NavigateConfig(planner=SMALL.model_copy(update={"temperature": 10.0}), controller=ControllerConfig(replan_hz=4.0))
    res = navigate_stage.run(config(tmp_path, navigate=nv), store, map_name=str(short), planner="greedy", policy=POLICY)
    art = res.artifact
    assert art.id == "t/iter-1/navigate-short-greedy-dish"
    assert {"metrics.json", "episodes.csv", "navigate.png"} <= set(art.manifest["files"])
    ep = json.loads((art.path / "metrics.json").read_text())["episodes"][0]
    assert ep["n_plans"] == 4 and not ep["success"] and ep["path_length"] > 0.3  # walked for 1 s
    assert art.metrics["episodes"] == 1


def test_a_model_reading_other_features_than_the_env_reports_is_rejected_before_simulation(tmp_path, no_sim):
    store = ArtifactStore(tmp_path / "a")
    step_meta = ModelMeta("vel90_step", 90, root_motion_index("vel90_step").tolist(), root_motion_sign("vel90_step").tolist())
    put_model(store, DishModel(APIAEConfig(), step_meta, seed=0), "dish")
    for run in (lambda c: navigate_stage.run(c, store, map_name="bugtrap", policy=POLICY),
                lambda c: evaluate_stage.run(c, store, policy=POLICY)):
        with pytest.raises(ConfigError, match="reads feature set 'vel90_step' but env.features is 'vel90'"):
            run(config(tmp_path))
        with pytest.raises(ConfigError, match="env.root_motion_steps is 2: pass --set env.root_motion_steps=3"):
            run(config(tmp_path, env={"features": "vel90_step", "root_motion_steps": 2}))


TIMING = {"plan_seconds", "plan_ms_mean"}  # wall time of the planner: the only fields a worker count may change


def _untimed(art):
    """metrics.json and episodes.csv of an artifact without its timing fields."""
    m = json.loads((art.path / "metrics.json").read_text())
    for ep in m["episodes"]:
        for k in TIMING & set(ep):
            del ep[k]
    with (art.path / "episodes.csv").open() as f:
        rows = [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]
    return m, rows


def test_evaluate_and_navigate_in_two_workers_give_the_single_process_metrics(tmp_path, monkeypatch):
    """The smoke profile's evaluate (3 tasks) and a 3-episode navigation, with workers = 1 (in this
    process) and 2 (spawned workers, each building its own env, policy and model): the same metrics
    to the digit, in episode order, under the same artifact identity."""
    short = tmp_path / "short.yaml"
    short.write_text((Path(__file__).parents[1] / "configs/maps/bugtrap.yaml").read_text()
                     .replace("time_limit: 40.0", "time_limit: 1.5").replace("name: bugtrap", "name: short"))
    smoke = Path(__file__).parents[1] / "configs/smoke.yaml"
    arts = {}
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        cfg = load_run_config(smoke, [f"artifact_root={root}", f"evaluate.workers={workers}",
                                      f"navigate.workers={workers}", "navigate.episodes=3", "evaluate.plots=false"])
        store = ArtifactStore(root)
        put_model(store, dish(), "dish", run="smoke")
        with monkeypatch.context() as m:
            if workers > 1:  # the episodes must run in the workers: this process builds no world
                m.setattr(HumanoidSetup, "build", lambda *a, **k: pytest.fail("a 2-worker run built its world here"))
            ev = evaluate_stage.run(cfg, store, policy=POLICY).artifact
            nv = navigate_stage.run(cfg, store, map_name=str(short), policy=POLICY).artifact
        arts[workers] = (ev, nv)
    for one, two in zip(arts[1], arts[2]):
        assert one.manifest["config_hash"] == two.manifest["config_hash"]  # workers: not part of the identity
        assert _untimed(one) == _untimed(two)
    ev_m, _ = _untimed(arts[2][0])
    assert [(e["task"], e["episode"]) for e in ev_m["episodes"]] == [("left", 0), ("straight", 0), ("right", 0)]
    nv_m, _ = _untimed(arts[2][1])
    assert [e["episode"] for e in nv_m["episodes"]] == [0, 1, 2]
    assert len({e["path_length"] for e in nv_m["episodes"]}) == 3  # three different episodes, not one thrice
