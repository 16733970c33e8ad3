"""`dishctl maps generate`: seeded clutter and traps, the same map for the same seed, each checked
feasible for the walker's footprint and turning radii before it is written (a blocked map is
rejected, an impossible request refused in one line), written as YAML the map loader reads."""

import pytest
from typer.testing import CliRunner

from dishctl.errors import ConfigError, InfeasibleError
from dishctl.planning import mapgen
from dishctl.planning.maps import load_map, parse_map
from dishctl.planning.walker import WalkerLimits

WALKER = WalkerLimits()


def arena(obstacles, yaw_deg=0.0):
    return parse_map({"name": "t", "bounds": {"x_min": -5, "x_max": 8, "y_min": -4, "y_max": 4},
                      "start": {"x": 0, "y": 0, "yaw_deg": yaw_deg}, "goal": {"x": 6, "y": 0, "radius": 0.5},
                      "body_radius": 0.45, "obstacles": obstacles})


def test_feasibility_rejects_a_blocked_map_and_one_too_tight_to_turn_in():
    assert mapgen.check_feasible(arena([]), WALKER).ok
    wall = {"type": "wall", "points": [[3, -4], [3, 4]], "thickness": 0.1}
    f = mapgen.check_feasible(arena([wall]), WALKER)
    assert not f.ok and "no gap of 2 x body_radius = 0.90 m" in f.reason
    # a 0.8 m slot in the wall: wide enough for a point, not for the body
    slot = [{"type": "wall", "points": [[3, -4], [3, -0.45]], "thickness": 0.1},
            {"type": "wall", "points": [[3, 0.45], [3, 4]], "thickness": 0.1}]
    assert not mapgen.check_feasible(arena(slot), WALKER).ok
    # facing away from the goal in a 2.0 m wide dead end: the body fits, a U-turn (2.6 m) does not
    pocket = [{"type": "wall", "points": [[-1.5, 1.05], [1.5, 1.05], [1.5, -1.05], [-1.5, -1.05]], "thickness": 0.1}]
    f = mapgen.check_feasible(arena(pocket, yaw_deg=0.0), WALKER)
    assert not f.ok and "no route the walker can turn" in f.reason
    f = mapgen.check_feasible(arena(pocket, yaw_deg=180.0), WALKER)  # facing out: walk out, round the arm
    assert f.ok and f.route_length > 6 + 2 * 1.5


@pytest.mark.parametrize("kind", ["clutter", "trap"])
def test_generation_is_deterministic_per_seed_and_the_yaml_loads(kind, tmp_path):
    a, b, c = mapgen.generate(kind, "hard", 3), mapgen.generate(kind, "hard", 3), mapgen.generate(kind, "hard", 4)
    assert a.text == b.text and a.text != c.text
    path = mapgen.write(a, tmp_path)
    assert path.name == f"{kind}-hard-s3.yaml"
    spec = load_map(path)
    assert spec == a.spec and spec.name == f"{kind}-hard-s3" and spec.body_radius == WALKER.body_radius
    assert mapgen.check_feasible(spec, WALKER).ok
    mapgen.write(a, tmp_path)  # the same content again: fine
    with pytest.raises(ConfigError, match="exists with other content"):
        mapgen.write(c.__class__(a.spec, c.text, c.seed, c.attempts, c.feasibility), tmp_path)


def test_levels_grow_harder_and_impossible_requests_are_refused():
    n = [len(mapgen.generate("clutter", lv, 0).spec.obstacles) for lv in mapgen.LEVEL_NAMES]
    assert n[0] < n[1] < n[2]
    with pytest.raises(InfeasibleError, match="a mouth of 0.8 m is narrower than the walker's body"):
        mapgen.generate("trap", depth=3.0, mouth=0.8)
    with pytest.raises(InfeasibleError, match="none of 2 draws is feasible"):
        mapgen.generate("clutter", density=0.6, gap=0.5, attempts=2)
    with pytest.raises(ConfigError, match="--mouth: not a parameter of clutter maps"):
        mapgen.generate("clutter", mouth=2.0)
    with pytest.raises(ConfigError, match="--level 'extreme'"):
        mapgen.generate("trap", "extreme")


def test_cli_writes_the_maps_and_refuses_in_one_line(tmp_path):
    from dishctl.cli import app

    r = CliRunner().invoke(app, ["maps", "generate", "--kind", "trap", "--level", "easy", "--count", "2", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trap-easy-s0.yaml", "trap-easy-s1.yaml"]
    r = CliRunner().invoke(app, ["maps", "generate", "--kind", "trap", "--mouth", "0.5", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "narrower than the walker's body" in r.output and "Traceback" not in r.output
