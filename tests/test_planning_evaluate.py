"""Trajectory-following metrics (Table Comp1/Comp2), the navigation metrics and their reports,
on the analytic unicycle (fast, exact)."""

import csv
import json

import numpy as np
import torch

from dishctl.planning.analytic import UnicycleModel, UnicyclePlant, arc_reference
from dishctl.planning.config import EvaluateConfig, NavigateConfig, PlannerConfig
from dishctl.planning.controller import EpisodeResult, HierarchicalController
from dishctl.planning.evaluate import evaluate_following, fmt_cell, path_errors, reconstruction_rms, write_report
from dishctl.planning.maps import load_map
from dishctl.planning.navigate import navigation_metrics, run_navigation_episode, summarise
from dishctl.planning.navigate import write_report as write_nav_report
from dishctl.planning.rewards import TrackingReward

torch.set_num_threads(1)
ARCS = {"left": 0.5, "straight": 0.0, "right": -0.5}


class FallingPlant(UnicyclePlant):
    """A unicycle that 'falls' after `t_fall` seconds."""

    def __init__(self, *a, t_fall=1.0, **k):
        super().__init__(*a, **k)
        self.t, self.t_fall = 0.0, t_fall

    def step(self, u):
        out = super().step(u)
        self.t += self.control_dt
        out["fell"] = self.t >= self.t_fall
        return out


def make_plant_factory(noise=0.0, fall_model=None):
    model = UnicycleModel()

    def make(name, task, seed):
        ref = arc_reference((0.0, 0.0, 0.0), model.speed, ARCS[task], 12.0, 0.1)
        cls = FallingPlant if name == fall_model else UnicyclePlant
        return cls(model, (0.0, 0.0, 0.0), yaw_noise_std=noise, seed=seed), ref, 0.1

    return make


def cfg(**kw):
    return EvaluateConfig(episodes=2, episode_s=4.0, planner=PlannerConfig(n_particles=256, u_bound=1.0), **kw)


def test_reconstruction_of_the_exact_model_is_zero_and_grows_with_plant_noise():
    model = UnicycleModel()
    for noise, lo, hi in ((0.0, 0.0, 1e-6), (0.3, 0.01, 1.0)):
        ref = arc_reference((0, 0, 0), 0.9, 0.4, 10.0)
        plant = UnicyclePlant(model, (0, 0, 0), yaw_noise_std=noise, seed=1)
        r = HierarchicalController(model, PlannerConfig(n_particles=128, u_bound=1.0)).run(plant, TrackingReward(ref, 0.1), 4.0)
        rec = reconstruction_rms(model, r.features, r.feature_u, window=10)
        assert lo <= rec <= hi, (noise, rec)


def test_path_errors_against_a_known_offset():
    # executed path = reference shifted by 0.3 m in Y; a plan equal to the reference
    t = np.arange(51) * 0.1
    ref = np.stack([t, np.zeros_like(t)], axis=1)
    poses = np.stack([t, np.full_like(t, 0.3), np.zeros_like(t)], axis=1)
    from dishctl.planning.controller import PlanRecord

    plan = PlanRecord(0.0, poses[0], np.stack([t[:11], np.zeros(11), np.zeros(11)], axis=1), np.zeros((0, 11, 2)), np.zeros((10, 1)), 0.0, 1.0)
    res = EpisodeResult(t, poses, np.zeros((50, 1)), np.zeros((6, 3)), np.zeros((5, 1)), [plan])
    e = path_errors(res, ref, 0.1, 0.1)
    assert np.isclose(e["ref_true"], 0.3) and np.isclose(e["plan_ref"], 0.0, atol=1e-9) and np.isclose(e["plan_true"], 0.3)


def test_following_report_tables_and_falls(tmp_path):
    models = {"unicycle": UnicycleModel(), "faller": UnicycleModel()}
    rep = evaluate_following(models, make_plant_factory(noise=0.05, fall_model="faller"), cfg())
    assert len(rep.episodes) == 2 * 3 * 2
    c1 = {r["model"]: r for r in rep.comp1()}
    good, bad = c1["unicycle"], c1["faller"]
    assert good["falls"] == 0 and good["ref_true"] < 0.1 and good["plan_ref"] < 0.15 and good["recon"] < 0.2
    assert bad["falls"] == 6 and fmt_cell(bad, "ref_true") == "F" and fmt_cell(bad, "plan_true") == "F"
    assert fmt_cell(bad, "plan_ref") != "F"  # the plan exists even when the humanoid fell
    assert "±" in fmt_cell(good, "ref_true")
    assert {(r["model"], r["task"]) for r in rep.comp2()} == {(m, t) for m in models for t in ARCS}
    files = write_report(rep, tmp_path)
    rows = list(csv.DictReader(open(files["comp1.csv"])))
    assert [r["model"] for r in rows] == ["unicycle", "faller"] and rows[1]["ref_true"] == "F"
    m = json.loads(files["metrics.json"].read_text())
    assert len(m["episodes"]) == 12 and (tmp_path / "paths_unicycle_iter1_left.png").stat().st_size > 1000


def test_navigation_metrics_and_report(tmp_path):
    spec = load_map("bugtrap")
    model = UnicycleModel()
    nav = NavigateConfig(planner=NavigateConfig().planner.model_copy(update={"n_particles": 64, "u_bound": 1.0}))
    plant = UnicyclePlant(model, spec.start.pose, spec.obstacle_set(), spec.body_radius, seed=0)
    res = run_navigation_episode(model, plant, spec, nav, torch.Generator().manual_seed(0))
    m = navigation_metrics(res, spec)
    assert m["success"] and m["time_to_goal"] < spec.time_limit and m["collisions"] == 0 and not m["fell"]
    # the path is longer than the straight line start -> goal, and never closer than the body radius
    assert m["path_length"] > np.linalg.norm(spec.goal_xy - spec.start.pose[:2]) + 3.0
    assert spec.body_radius <= m["min_clearance"] < 1.0 and m["final_distance"] < spec.goal.radius
    assert m["n_plans"] == int(np.ceil(m["time_to_goal"] * 4.0 - 1e-9))
    files = write_nav_report([m], [res], spec, tmp_path, "test")
    assert summarise([m])["success_rate"] == 1.0 and files["navigate.png"].stat().st_size > 1000


def test_controller_counts_contact_events_not_steps_and_stops_on_fall():
    model = UnicycleModel()

    class Scripted(UnicyclePlant):
        pattern = [False, True, True, False, True, False, False, False]

        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.i = 0

        def step(self, u):
            out = super().step(u)
            out["collision"] = self.pattern[self.i % len(self.pattern)]
            out["fell"] = self.i == 7
            self.i += 1
            return out

    ctl = HierarchicalController(model, PlannerConfig(n_particles=16, horizon=5))
    res = ctl.run(Scripted(model, (0, 0, 0)), TrackingReward(np.zeros((1, 2)), 0.1), 10.0)
    assert res.collisions == 2 and res.contacts.sum() == 3
    assert res.fell and np.isclose(res.fall_time, 8 / 30) and len(res.poses) == 9
    m = navigation_metrics(res, load_map("bugtrap"))
    assert m["collisions"] == 2 and np.isclose(m["contact_seconds"], 3 / 30) and m["fell"] and not m["success"]
