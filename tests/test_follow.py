"""`dishctl follow`: path files (YAML, CSV) validated with the file and field named, the reference
time-indexed at a speed or at the waypoints' times, paths the walker cannot follow refused before
any simulation (warned where only hard), the shipped example paths, the pipeline entry, and a short
end-to-end run on the smoke profile (DeepMimic walk policy, randomly initialised DISH model)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dishctl.config import load_run_config
from dishctl.errors import ConfigError, InfeasibleError
from dishctl.latent.apiae import DishModel
from dishctl.latent.config import APIAEConfig
from dishctl.latent.io import ModelMeta
from dishctl.planning.maps import parse_map
from dishctl.planning.paths import check_path, load_path, parse_path, place, reference
from dishctl.planning.walker import WalkerLimits
from dishctl.sim.features import n_features, root_motion_index, root_motion_sign
from dishctl.store import ArtifactKey, ArtifactStore
from stages import follow as follow_stage

torch.set_num_threads(1)
ROOT = Path(__file__).parents[1]
POLICY = "deepmimic:humanoid3d_walk"
WALKER = WalkerLimits()


def corner(radius: float | None, step_deg: float = 5.0) -> list[tuple[float, float]]:
    """2 m east, a 90-degree left turn (sharp, or an arc of `radius`), 2 m north."""
    if radius is None:
        return [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)]
    arc = [(2.0 + radius * math.cos(math.radians(a)), radius + radius * math.sin(math.radians(a)))
           for a in np.arange(-90.0, 0.0 + 1e-9, step_deg)]
    return [(0.0, 0.0), *arc, (2.0 + radius, radius + 2.0)]


def test_yaml_and_csv_paths_load_and_bad_files_name_the_field(tmp_path):
    (tmp_path / "p.csv").write_text("x,y,t\n0,0,0\n1,0,1.25\n2,0.5,2.5\n")
    p = load_path(tmp_path / "p.csv")
    assert p.name == "p" and p.times == [0.0, 1.25, 2.5] and len(p.waypoints) == 3
    (tmp_path / "bad.csv").write_text("x,z\n0,0\n")
    with pytest.raises(ConfigError, match=r"bad.csv: line 1: header 'x,z'"):
        load_path(tmp_path / "bad.csv")
    (tmp_path / "nan.csv").write_text("x,y\n0,0\n1,oops\n")
    with pytest.raises(ConfigError, match=r"nan.csv: line 3: not a number"):
        load_path(tmp_path / "nan.csv")
    with pytest.raises(ConfigError, match=r"q.yaml: times: not increasing at index 2"):
        parse_path({"waypoints": [[0, 0], [1, 0], [2, 0]], "times": [0, 1, 1]}, "q.yaml")
    with pytest.raises(ConfigError, match="times and speed: give one of them"):
        parse_path({"waypoints": [[0, 0], [1, 0]], "times": [0, 1], "speed": 0.8}, "q.yaml")
    with pytest.raises(ConfigError, match=r"q.yaml: waypoints"):
        parse_path({"waypoints": [[0, 0]]}, "q.yaml")
    with pytest.raises(ConfigError, match="speeed"):
        parse_path({"waypoints": [[0, 0], [1, 0]], "speeed": 1}, "q.yaml")
    with pytest.raises(ConfigError, match="path 'no_such_path': no such file"):
        load_path("no_such_path")


def test_reference_is_time_indexed_at_the_speed_or_the_times():
    spec = parse_path({"waypoints": [[0, 0], [2, 0], [2, 2]]})
    ref, duration = reference(spec, 0.8, dt=0.1)
    assert duration == pytest.approx(5.0)
    assert np.allclose(np.linalg.norm(np.diff(ref, axis=0), axis=1), 0.08)  # 0.8 m/s x 0.1 s, round the corner too
    assert np.allclose(ref[-1], [2, 2]) and np.allclose(ref[25], [2, 0])
    timed = parse_path({"waypoints": [[0, 0], [1, 0], [1, 3]], "times": [1.0, 2.0, 3.0]})
    ref, duration = reference(timed, None)
    assert duration == pytest.approx(2.0) and np.allclose(ref[5], [0.5, 0]) and np.allclose(ref[15], [1, 1.5])
    # placed on a walker at (3, 1) heading north: the path's first segment (east) turns north
    moved = place(ref, timed.start_pose(), np.array([3.0, 1.0, math.pi / 2]))
    assert np.allclose(moved[0], [3, 1]) and np.allclose(moved[10], [3, 2]) and np.allclose(moved[-1], [0, 2])


def test_turns_tighter_than_the_walker_are_refused_and_hard_ones_warned():
    with pytest.raises(InfeasibleError, match=r"sharp.yaml: the path turns left with radius 0.35 m at \(2.00, 0.00\)"):
        check_path(parse_path({"waypoints": corner(None)}), WALKER, "sharp.yaml")
    # a right turn of 0.9 m: within the left side's 0.85 m at |h| = 1 but below the right's 1.12 m
    mirrored = [(x, -y) for x, y in corner(0.9)]
    (warning,) = check_path(parse_path({"waypoints": mirrored}), WALKER, "r.yaml")
    assert "right turn" in warning and "needs |h| > 1" in warning
    assert check_path(parse_path({"waypoints": corner(0.9)}), WALKER, "l.yaml") == []
    with pytest.raises(InfeasibleError, match="turns left with radius 0.5"):
        check_path(parse_path({"waypoints": corner(0.5)}), WALKER, "l.yaml")


def test_a_path_outside_the_map_or_through_an_obstacle_is_refused():
    world = parse_map({"name": "box", "bounds": {"x_min": -1, "x_max": 3, "y_min": -1, "y_max": 4},
                       "start": {"x": 0, "y": 0}, "goal": {"x": 2.5, "y": 3.5},
                       "obstacles": [{"type": "cylinder", "center": [3.0, 2.0], "radius": 0.3}]})
    spec = parse_path({"waypoints": corner(1.0)})  # ends at (3, 3): on the edge of x_max = 3
    with pytest.raises(InfeasibleError, match=r"lies inside obstacles\[0:cylinder\] of map 'box'"):
        check_path(spec, WALKER, "c.yaml", world)
    far = parse_path({"waypoints": [(0, 0), (0, 5)]})
    with pytest.raises(InfeasibleError, match=r"\(0.00, 4.05\) 4.05 m along lies outside map 'box'"):
        check_path(far, WALKER, "far.yaml", world)
    near = parse_path({"waypoints": [(0, 0), (2.4, 0), (2.4, 3)]})  # 0.3 m from the cylinder's surface
    with pytest.raises(InfeasibleError):  # its sharp corner, first
        check_path(near, WALKER, "n.yaml", world)
    (warning,) = check_path(parse_path({"waypoints": [(2.4, -0.5), (2.4, 3.5)]}), WALKER, "n.yaml", world)
    assert "passes 0.30 m from obstacles[0:cylinder]" in warning


@pytest.mark.parametrize("name", ["s_curve", "figure_eight", "rounded_square"])
def test_shipped_example_paths_resolve_by_name_and_are_within_the_walker(name):
    spec = load_path(name)
    assert spec.name == name and spec.length > 5
    assert check_path(spec, WALKER, name) == []


def test_pipeline_runs_follow_per_path_at_the_last_iteration(tmp_path):
    from stages.pipeline import planned_steps

    cfg = load_run_config(ROOT / "configs/smoke.yaml", [f"artifact_root={tmp_path}", "pipeline.paths=[s_curve, rounded_square]"])
    steps = [(n, it, o) for _, n, it, o in planned_steps(cfg) if n == "follow"]
    assert [(it, o["path"]) for _, it, o in steps] == [(cfg.iterations, "s_curve"), (cfg.iterations, "rounded_square")]
    cfg = load_run_config(ROOT / "configs/smoke.yaml", [f"artifact_root={tmp_path}"])
    assert not [n for _, n, _, _ in planned_steps(cfg) if n == "follow"]  # default: no paths


def smoke(tmp_path, *sets):
    return load_run_config(ROOT / "configs/smoke.yaml", ["run=t", f"artifact_root={tmp_path / 'a'}", *sets])


def put_dish(store):
    meta = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
    m = DishModel(APIAEConfig(), meta, seed=0)
    m.x_mean[m.rm_index[0]] = 0.9  # walking forward
    with store.writer(ArtifactKey("t", 1, "fit-latent", "dish"), {"fake": "dish"}, seed=0) as w:
        m.save(w.dir / "model.pt")


def test_an_infeasible_path_fails_before_any_simulation(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("simulation started before the path was checked")

    monkeypatch.setattr(follow_stage, "make_env", boom)
    store = ArtifactStore(tmp_path / "a")
    put_dish(store)
    sharp = tmp_path / "sharp.yaml"
    sharp.write_text("waypoints: [[0, 0], [2, 0], [2, 2]]\n")
    with pytest.raises(InfeasibleError, match="sharp.yaml: the path turns left"):
        follow_stage.run(smoke(tmp_path), store, path=str(sharp), policy=POLICY)
    with pytest.raises(InfeasibleError, match=r"figure_eight.yaml: the point .* inside obstacles\[0:wall\] of map 'bugtrap'"):
        follow_stage.run(smoke(tmp_path), store, path="figure_eight", map_name="bugtrap", policy=POLICY)


def test_follow_stage_end_to_end_on_the_smoke_profile(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    put_dish(store)
    # seed 1: DeepMimic's walk under the random model's commands walks the 1.5 s (at the run's seed 0 it falls at 0.7 s)
    cfg = smoke(tmp_path, "follow.episodes=1", "follow.episode_s=1.5", "follow.speed_probe_s=1.0", "seed=1")
    res = follow_stage.run(cfg, store, path="s_curve", policy=POLICY)
    art = res.artifact
    assert art.id == "t/iter-1/follow-s_curve-dish"
    assert {"metrics.json", "episodes.csv", "follow.png"} <= set(art.manifest["files"])
    m = art.metrics
    assert m["episodes"] == 1 and m["speed_source"] == "measured" and 0.3 < m["ref_speed"] < 1.5
    assert m["ref_speed"] == m["walker_speed"]
    for k in ("ref_true", "ref_cross", "speed", "plan_ref", "plan_true", "recon", "plan_ref_seg"):
        assert k in m
    ep = json.loads((art.path / "metrics.json").read_text())["episodes"][0]
    assert ep["task"] == "s_curve" and ep["plan_ref"] > 0
    if not ep["fell"]:
        assert ep["n_plans"] == 2  # 1 Hz over 1.5 s
        assert m["ref_true"] is not None and m["ref_cross"] <= m["ref_true"] + 1e-9
    else:
        assert m["ref_true"] is None and m["falls"] == 1  # F, as in Comp1
    assert follow_stage.run(cfg, store, path="s_curve", policy=POLICY).up_to_date
    assert follow_stage.run(cfg, store, path=str(ROOT / "configs/paths/s_curve.yaml"), policy=POLICY).up_to_date


def test_follow_in_a_map_runs_among_its_obstacles(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    put_dish(store)
    world = tmp_path / "room.yaml"
    world.write_text("name: room\nbounds: {x_min: -4, x_max: 6, y_min: -3, y_max: 3}\nstart: {x: 1, y: 1}\n"
                     "goal: {x: 5, y: 1}\nbody_radius: 0.45\nobstacles:\n  - {type: cylinder, center: [3, -1.5], radius: 0.4}\n")
    line = tmp_path / "line.csv"
    line.write_text("x,y\n1,1\n5,1\n")
    cfg = smoke(tmp_path, "follow.episodes=1", "follow.episode_s=1.0", "follow.speed=0.8", "seed=1")
    art = follow_stage.run(cfg, store, path=str(line), map_name=str(world), policy=POLICY).artifact
    assert art.id == "t/iter-1/follow-line-room-dish"
    m = art.metrics
    assert m["speed_source"] == "config" and m["ref_speed"] == 0.8 and m["collisions"] == 0
    ep = json.loads((art.path / "metrics.json").read_text())["episodes"][0]
    assert ep["n_plans"] >= 1


def test_a_reference_faster_than_the_walker_is_warned():
    from dishctl.planning.paths import pace_warning

    assert pace_warning(0.8, 0.82, "p") is None
    w = pace_warning(1.6, 0.8, "p.csv")
    assert w is not None and "p.csv: the reference runs at 1.60 m/s, the walker at 0.80 m/s" in w and "behind" in w
