"""Map schema: shipped maps load; bad input is a ConfigError naming the file and the field."""

import math

import pytest
import torch

from dishctl.errors import ConfigError
from dishctl.planning.maps import MAPS_DIR, load_map, parse_map, resolve_map_path

torch.set_num_threads(1)

GOOD = """
name: t
bounds: {x_min: -5, x_max: 5, y_min: -5, y_max: 5}
start: {x: 0, y: 0, yaw_deg: 90}
goal: {x: 4, y: 0, radius: 0.5}
body_radius: 0.3
obstacles:
  - {type: box, center: [2, 0], size: [0.5, 2.0], yaw_deg: 0}
  - {type: cylinder, center: [-2, 2], radius: 0.5}
  - {type: wall, points: [[-3, -3], [3, -3], [3, -2]], thickness: 0.1}
"""


def write(tmp_path, text, name="m.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_maps_load_by_bare_name():
    for name in ("bugtrap", "cluttered.yaml"):
        spec = load_map(name)
        assert spec.obstacles, name
        assert resolve_map_path(name).parent == MAPS_DIR
    trap = load_map("bugtrap")
    assert trap.name == "bugtrap"
    # the trap opens away from the goal: the wall's open ends lie on the side opposite the goal
    wall = trap.obstacles[0]
    ends_x = [wall.points[0][0], wall.points[-1][0]]
    assert all(x < trap.start.x for x in ends_x) and trap.goal.x > trap.start.x


def test_good_map_parses_and_packs_geometry(tmp_path):
    spec = load_map(write(tmp_path, GOOD))
    assert math.isclose(spec.start.pose[2], math.pi / 2)
    geo = spec.obstacle_set()
    # walls become one box per segment (as the pybullet scene builds them)
    assert geo.circles.shape == (1, 3) and geo.boxes.shape == (3, 5) and geo.segments.shape == (0, 5)
    assert geo.labels == ["1:cylinder", "0:box", "2:wall", "2:wall"]
    # the wall from (-3, -3) to (3, -3), 0.1 thick: 0.05 from its centre line, also past its ends
    d = geo.distance(torch.tensor([[0.0, -2.5], [3.3, -3.0], [0.0, -3.0]]))
    assert torch.allclose(d, torch.tensor([0.45, 0.25, -0.05]), atol=1e-5)


def test_start_overlapping_obstacle_is_rejected(tmp_path):
    bad = GOOD.replace("start: {x: 0, y: 0,", "start: {x: 1.8, y: 0,")
    with pytest.raises(ConfigError) as e:
        load_map(write(tmp_path, bad, "overlap.yaml"))
    msg = str(e.value)
    assert "overlap.yaml" in msg and "start" in msg and "0:box" in msg


def test_start_within_body_radius_of_obstacle_is_rejected(tmp_path):
    # the box face is at x = 1.75; 1.5 is outside the box but inside the inflated obstacle
    bad = GOOD.replace("start: {x: 0, y: 0,", "start: {x: 1.5, y: 0,")
    with pytest.raises(ConfigError, match="start"):
        load_map(write(tmp_path, bad))


def test_goal_outside_bounds_is_rejected(tmp_path):
    bad = GOOD.replace("goal: {x: 4,", "goal: {x: 7,")
    with pytest.raises(ConfigError) as e:
        load_map(write(tmp_path, bad, "far.yaml"))
    assert "far.yaml" in str(e.value) and "goal" in str(e.value) and "outside the bounds" in str(e.value)


def test_malformed_yaml_names_file_and_line(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_map(write(tmp_path, "name: x\nbounds: {x_min: -5, x_max: 5\nstart: [", "broken.yaml"))
    assert "broken.yaml" in str(e.value) and "malformed YAML" in str(e.value) and "line" in str(e.value)


def test_unknown_key_and_bad_obstacle_name_the_field(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_map(write(tmp_path, GOOD + "colour: red\n"))
    assert "colour" in str(e.value)
    bad = GOOD.replace("{type: cylinder, center: [-2, 2], radius: 0.5}", "{type: cylinder, center: [-2, 2], radius: -1}")
    with pytest.raises(ConfigError) as e:
        load_map(write(tmp_path, bad))
    assert "obstacles.1" in str(e.value) and "radius" in str(e.value)
    bad = GOOD.replace("type: box", "type: pyramid")
    with pytest.raises(ConfigError, match="obstacles.0"):
        load_map(write(tmp_path, bad))


def test_missing_map_and_non_mapping(tmp_path):
    with pytest.raises(ConfigError, match="no_such_map"):
        load_map("no_such_map")
    with pytest.raises(ConfigError, match="mapping"):
        parse_map([1, 2, 3], "list.yaml")


def test_yaml_is_loaded_safely(tmp_path):
    # a python object tag must not be constructed
    evil = GOOD + "description: !!python/object/apply:os.system ['echo pwned']\n"
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_map(write(tmp_path, evil))
