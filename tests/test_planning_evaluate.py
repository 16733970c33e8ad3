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


def test_segment_errors_score_only_the_part_of_each_plan_executed_before_replanning():
    # a 2 s plan (20 steps) drifting 0.1 m sideways a step from the executed path (= the reference),
    # replanned every 10 steps: the segment figures are over k = 1..10 only, the whole ones over 1..20
    from dishctl.planning.controller import PlanRecord

    t = np.arange(31) * 0.1
    line = np.stack([t, np.zeros_like(t)], axis=1)
    poses = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    k = np.arange(21)
    path = np.stack([k * 0.1, k * 0.1, np.zeros(21)], axis=1)
    plan = PlanRecord(0.0, poses[0], path, np.zeros((0, 21, 2)), np.zeros((20, 1)), 0.0, 1.0)
    res = EpisodeResult(t, poses, np.zeros((30, 1)), np.zeros((4, 3)), np.zeros((3, 1)), [plan])
    e = path_errors(res, line, 0.1, 0.1, seg_steps=10)
    seg, whole = np.sqrt(np.mean((0.1 * k[1:11]) ** 2)), np.sqrt(np.mean((0.1 * k[1:]) ** 2))
    assert np.isclose(e["plan_true_seg"], seg) and np.isclose(e["plan_ref_seg"], seg)
    assert np.isclose(e["plan_true"], whole) and np.isclose(e["plan_ref"], whole)
    assert "plan_true_seg" not in path_errors(res, line, 0.1, 0.1)  # only when asked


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


def test_cross_track_and_speed_split_ref_true_into_steering_and_pace():
    # the walker on the reference's own straight line at 0.8 of its pace: ref_true grows along the
    # path, the cross-track part stays 0; shifted 0.3 m sideways at full pace: both are 0.3
    t = np.arange(101) * 0.1
    ref = np.stack([t, np.zeros_like(t)], axis=1)
    slow = EpisodeResult(t, np.stack([0.8 * t, np.zeros_like(t), np.zeros_like(t)], axis=1),
                         np.zeros((100, 1)), np.zeros((11, 3)), np.zeros((10, 1)), [])
    e = path_errors(slow, ref, 0.1, 0.1)
    assert e["ref_true"] > 0.9 and np.isclose(e["ref_cross"], 0.0, atol=1e-9) and np.isclose(e["speed"], 0.8)
    side = EpisodeResult(t, np.stack([t, np.full_like(t, 0.3), np.zeros_like(t)], axis=1),
                         np.zeros((100, 1)), np.zeros((11, 3)), np.zeros((10, 1)), [])
    e = path_errors(side, ref, 0.1, 0.1)
    assert np.isclose(e["ref_true"], 0.3) and np.isclose(e["ref_cross"], 0.3) and np.isclose(e["speed"], 1.0)
    # a reference that loops back: a point near its far end in space but early in time is not matched to it
    ang = np.linspace(0.0, 2 * np.pi, 101)
    loop = np.stack([np.sin(ang), 1.0 - np.cos(ang)], axis=1) * 2.0  # a 2 m circle through the origin, 10 s
    still = EpisodeResult(t[:11], np.zeros((11, 3)) + [0.0, -0.5, 0.0], np.zeros((10, 1)), np.zeros((2, 3)),
                          np.zeros((1, 1)), [])
    assert path_errors(still, loop, 0.1, 0.1)["ref_cross"] > 0.45  # nearest within +-3 s only


class _RecordingModel(UnicycleModel):
    """A unicycle whose inference records how many history frames (and commands) it was given."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def initial_state(self, x_hist, n, generator=None, h_hist=None):
        self.seen.append((int(x_hist.shape[0]), None if h_hist is None else np.asarray(h_hist).copy()))
        return super().initial_state(x_hist, n, generator)


def test_a_lead_in_history_reaches_the_first_plan_and_is_not_scored():
    model = _RecordingModel()
    ref = arc_reference((0, 0, 0), model.speed, 0.0, 8.0, 0.1)
    plant = UnicyclePlant(model, (0, 0, 0), seed=0)
    x0 = plant.features()
    hist = (np.repeat(x0[None], 10, axis=0), np.full((10, 1), 0.7, dtype=np.float32))
    ctl = HierarchicalController(model, PlannerConfig(n_particles=32, u_bound=1.0))
    res = ctl.run(plant, TrackingReward(ref, 0.1), 2.0, history=hist)
    n_first, h_first = model.seen[0]
    assert n_first == 10 and np.allclose(h_first[:9], 0.7)  # the last row is the command now held
    assert len(res.features) == len(res.feature_u) + 1 == 21  # only the episode's own frames
    assert res.t[0] == 0.0 and len(res.poses) == 61
    plant2 = UnicyclePlant(model, (0, 0, 0), seed=0)
    model.seen.clear()
    HierarchicalController(model, PlannerConfig(n_particles=32, u_bound=1.0)).run(plant2, TrackingReward(ref, 0.1), 2.0)
    assert model.seen[0][0] == 1  # without it the first plan sees the start frame alone


def test_lead_in_walks_whole_model_steps_under_the_task_command():
    from dishctl.planning.evaluate import lead_in

    class Env:
        dt, h = 1.0 / 30.0, np.array([-1.0])

        def __init__(self):
            self.k, self.hs = 0, []

        def step(self, a):
            self.k += 1
            self.hs.append(float(a[0]))
            return np.zeros(1), 0.0, False, False, {"features": np.array([self.k], dtype=np.float32)}

    env = Env()
    obs, info, (x, u) = lead_in(env, lambda o, h: h.copy(), np.zeros(1), {"features": np.array([0.0], dtype=np.float32)}, 1.0, 0.1)
    assert env.k == 30 and set(env.hs) == {-1.0}  # 10 model steps of 3 control steps, policy fed h = env.h
    assert x[:, 0].tolist() == [0, 3, 6, 9, 12, 15, 18, 21, 24, 27] and np.all(u == -1.0) and info["features"][0] == 30
    assert lead_in(Env(), lambda o, h: h, np.zeros(1), {"features": np.zeros(1)}, 0.0, 0.1)[2] is None
    # an action-searching model's history holds the actions (36-D), not h
    x, u = lead_in(Env(), lambda o, h: np.full(36, 0.5), np.zeros(1), {"features": np.zeros(1)}, 1.0, 0.1, record_actions=True)[2]
    assert u.shape == (10, 36) and np.all(u == 0.5)
