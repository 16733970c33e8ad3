"""Seeded obstacle fields for navigation (`dishctl maps generate`), written as ordinary map YAML.

Two kinds, each at three named difficulty levels (`LEVELS`) or with its parameters given:

    clutter   cylinders and rotated boxes between start and goal: `density` obstacles per m^2 of the
              field between them (7 m x 6 m), every two at least `gap` metres apart (surface to surface, by their
              bounding circles, so the true gaps are at least that wide)
    trap      the bug trap (configs/maps/bugtrap.yaml) drawn at random: a U of thin walls around the
              start, closed toward the goal, arms `depth` metres long with `mouth` metres of clear width
              between them; the start 1 m from the closed end, facing the opening within +-15 degrees,
              so the way to the goal leads away from it, out of the U and round an arm (a greedy
              planner turns toward the goal and meets the wall); the goal 4-6 m beyond the closed end,
              the whole map turned by a random angle

Before a map is written it is checked feasible for the walker (`check_feasible`): a search over
planar poses (x, y, heading) with the walker's own moves (arcs of its |h| = 1 turning radii left and
right, and straight steps; `WalkerLimits`) from the start pose to the goal disc, every pose keeping
`body_radius` from each obstacle and the arena's edge. An infeasible draw is redrawn (the next
attempt's seed); when none of `attempts` draws is feasible the request is refused with one line
(`InfeasibleError`). The same (kind, level or parameters, seed) gives the same map, byte for byte.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import yaml

from dishctl.errors import ConfigError, InfeasibleError
from dishctl.planning.maps import MapSpec, parse_map
from dishctl.planning.walker import WalkerLimits

Kind = Literal["clutter", "trap"]
KINDS: tuple[str, ...] = ("clutter", "trap")
LEVEL_NAMES: tuple[str, ...] = ("easy", "medium", "hard")
#: The named difficulty levels. Clutter: more obstacles, narrower gaps (the body needs 2 x 0.45 m).
#: Trap: deeper arms (a longer walk away from the goal) and a narrower U (less room to correct the
#: heading on the way out; the body needs 0.9 m; the shipped bug trap is 3.5 m deep, 2.0 m wide).
#: None is wide enough to turn round in: a U-turn at the left radius 0.85 m needs 2 x 0.85 + 2 x 0.45 = 2.6 m.
LEVELS: dict[str, dict[str, dict[str, float]]] = {
    "clutter": {"easy": {"density": 0.12, "gap": 2.0}, "medium": {"density": 0.19, "gap": 1.5},
                "hard": {"density": 0.24, "gap": 1.2}},
    "trap": {"easy": {"depth": 2.0, "mouth": 2.4}, "medium": {"depth": 3.0, "mouth": 2.1},
             "hard": {"depth": 4.0, "mouth": 1.8}},
}
GOAL_RADIUS = 0.5
WALL = 0.1  # trap wall thickness [m]


@dataclass(frozen=True)
class Feasibility:
    """The outcome of `check_feasible`: ok, and the route's length [m] or why there is none."""

    ok: bool
    route_length: float | None = None
    reason: str = ""
    expanded: int = 0


class _Clearance:
    """Distance [m] from a point to the nearest obstacle surface or arena edge, tabulated on a grid
    once (the search reads it at every pose it tries)."""

    def __init__(self, spec: MapSpec, res: float = 0.05):
        b = spec.bounds
        self.res, self.x0, self.y0 = res, b.x_min, b.y_min
        self.nx = int(math.ceil((b.x_max - b.x_min) / res)) + 1
        self.ny = int(math.ceil((b.y_max - b.y_min) / res)) + 1
        gx, gy = np.meshgrid(self.x0 + res * np.arange(self.nx), self.y0 + res * np.arange(self.ny), indexing="ij")
        pts = torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], axis=1), dtype=torch.float32)
        d = spec.bounds2d().inside_distance(pts)
        geo = spec.obstacle_set()
        if geo.n:
            d = torch.minimum(d, geo.distance(pts))
        self.table = d.numpy().reshape(self.nx, self.ny)

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = np.clip(np.round((x - self.x0) / self.res).astype(int), 0, self.nx - 1)
        j = np.clip(np.round((y - self.y0) / self.res).astype(int), 0, self.ny - 1)
        inside = (x >= self.x0) & (y >= self.y0) & (i < self.nx) & (j < self.ny)
        return np.where(inside, self.table[i, j], -1.0)


def check_feasible(spec: MapSpec, walker: WalkerLimits, cell: float = 0.15, heading_bins: int = 24,
                   max_expansions: int = 200_000) -> Feasibility:
    """Whether the walker can go from the map's start pose to its goal disc (see the module
    docstring): a hybrid-A* search whose moves turn the heading by one bin (360 / heading_bins
    degrees) on an arc of the left or right |h| = 1 radius, or step straight by `cell`, each checked
    every 0.05 m to keep `body_radius` from the obstacles and the edge; poses are told apart by
    (cell, cell, bin). The obstacles are the map's `body_radius`-inflated ones (the walker's, if larger)."""
    from scipy import ndimage

    clear = _Clearance(spec)
    body = max(float(spec.body_radius), walker.body_radius)
    start, goal = spec.start.pose, spec.goal_xy
    free = clear.table >= body
    labels, _ = ndimage.label(free)
    si = (int(round((start[0] - clear.x0) / clear.res)), int(round((start[1] - clear.y0) / clear.res)))
    if clear.at(np.array([start[0]]), np.array([start[1]]))[0] < body:
        return Feasibility(False, reason=f"the start is within body_radius {body} m of an obstacle or the edge")
    gx, gy = np.meshgrid(clear.x0 + clear.res * np.arange(clear.nx), clear.y0 + clear.res * np.arange(clear.ny), indexing="ij")
    at_goal = ((gx - goal[0]) ** 2 + (gy - goal[1]) ** 2 <= spec.goal.radius ** 2) & free
    if not at_goal.any() or labels[si] == 0 or not (labels[at_goal] == labels[si]).any():
        return Feasibility(False, reason=f"no gap of 2 x body_radius = {2 * body:.2f} m leads from the start to the goal")

    dtheta = 2 * math.pi / heading_bins
    # the moves: (heading change, length, radius or None for straight)
    moves = [(dtheta, walker.radius_left * dtheta, walker.radius_left),
             (-dtheta, walker.radius_right * dtheta, walker.radius_right), (0.0, cell, None)]

    def sweep(x: float, y: float, th: float, dth: float, length: float, r: float | None) -> tuple[np.ndarray, np.ndarray, float]:
        n = max(2, int(math.ceil(length / 0.05)) + 1)
        u = np.linspace(0.0, 1.0, n)[1:]
        if r is None:
            return x + u * length * math.cos(th), y + u * length * math.sin(th), th
        side = 1.0 if dth > 0 else -1.0
        cx, cy = x - side * r * math.sin(th), y + side * r * math.cos(th)  # centre of the turn
        a = th + u * dth
        return cx + side * r * np.sin(a), cy - side * r * np.cos(a), th + dth

    def key(x: float, y: float, th: float) -> tuple[int, int, int]:
        return int(round(x / cell)), int(round(y / cell)), int(round(th / dtheta)) % heading_bins

    def h(x: float, y: float) -> float:
        return max(0.0, math.hypot(x - goal[0], y - goal[1]) - spec.goal.radius)

    openq: list[tuple[float, float, float, float, float]] = [(h(start[0], start[1]), 0.0, start[0], start[1], start[2])]
    seen = {key(start[0], start[1], start[2])}
    expanded = 0
    while openq and expanded < max_expansions:
        _, g, x, y, th = heapq.heappop(openq)
        expanded += 1
        if math.hypot(x - goal[0], y - goal[1]) <= spec.goal.radius:
            return Feasibility(True, route_length=g, expanded=expanded)
        for dth, length, r in moves:
            xs, ys, th2 = sweep(x, y, th, dth, length, r)
            k = key(xs[-1], ys[-1], th2)
            if k in seen or (clear.at(xs, ys) < body).any():
                continue
            seen.add(k)
            heapq.heappush(openq, (g + length + h(xs[-1], ys[-1]), g + length, float(xs[-1]), float(ys[-1]), th2))
    if expanded >= max_expansions:
        return Feasibility(False, reason=f"no route found in {max_expansions} search steps", expanded=expanded)
    return Feasibility(False, reason=f"no route the walker can turn (radii {walker.radius_left:.2f} m left, "
                       f"{walker.radius_right:.2f} m right at |h| = 1) keeping body_radius {body} m", expanded=expanded)


def level_params(kind: str, level: str | None, **given: float | None) -> dict[str, float]:
    """The parameters of `kind` at `level` (default medium) with the given ones laid over them."""
    if kind not in LEVELS:
        raise ConfigError(f"--kind {kind!r}: not a map kind; known: {', '.join(KINDS)}")
    if level is not None and level not in LEVELS[kind]:
        raise ConfigError(f"--level {level!r}: not a difficulty level; known: {', '.join(LEVEL_NAMES)}")
    out = dict(LEVELS[kind][level or "medium"])
    for k, v in given.items():
        if v is None:
            continue
        if k not in out:
            raise ConfigError(f"--{k}: not a parameter of {kind} maps (they take {', '.join('--' + p for p in out)})")
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{k} {v}: must be a positive number")
        out[k] = float(v)
    return out


def _clutter(rng: np.random.Generator, density: float, gap: float, walker: WalkerLimits) -> dict[str, Any]:
    """A clutter field: start (0, 0) facing +X, goal 10 m ahead, obstacles in x [1.5, 8.5], y [-3, 3]
    (a band round the straight line, in a 10 m wide arena: the way round the field is long)."""
    goal = (10.0, float(np.round(rng.uniform(-1.5, 1.5), 2)))
    field = (1.5, 8.5, -3.0, 3.0)
    n = int(round(density * (field[1] - field[0]) * (field[3] - field[2])))
    keep_out = walker.body_radius + 0.6  # room round the start and the goal
    placed: list[tuple[float, float, float]] = []  # (x, y, bounding radius)
    obstacles: list[dict[str, Any]] = []
    for _ in range(200 * max(1, n)):
        if len(obstacles) >= n:
            break
        x, y = float(rng.uniform(field[0], field[1])), float(rng.uniform(field[2], field[3]))
        if rng.random() < 0.5:
            r = float(rng.uniform(0.3, 0.5))
            ob: dict[str, Any] = {"type": "cylinder", "center": [round(x, 2), round(y, 2)], "radius": round(r, 2)}
        else:
            lx, ly = float(rng.uniform(0.5, 1.4)), float(rng.uniform(0.4, 0.8))
            r = 0.5 * math.hypot(lx, ly)
            ob = {"type": "box", "center": [round(x, 2), round(y, 2)], "size": [round(lx, 2), round(ly, 2)],
                  "yaw_deg": round(float(rng.uniform(-90, 90)), 1)}
        if any(math.hypot(x - px, y - py) - r - pr < gap for px, py, pr in placed):
            continue
        if math.hypot(x, y) - r < keep_out or math.hypot(x - goal[0], y - goal[1]) - r < keep_out:
            continue
        placed.append((x, y, r + 0.01))  # the rounding to 1 cm
        obstacles.append(ob)
    return {"bounds": {"x_min": -2.0, "x_max": 12.0, "y_min": -5.0, "y_max": 5.0},
            "start": {"x": 0.0, "y": 0.0, "yaw_deg": 0.0}, "goal": {"x": goal[0], "y": goal[1], "radius": GOAL_RADIUS},
            "time_limit": 40.0, "obstacles": obstacles, "_placed": len(obstacles), "_asked": n}


def _trap(rng: np.random.Generator, depth: float, mouth: float, walker: WalkerLimits) -> dict[str, Any]:
    """A U open away from the goal around the start, which faces the opening; turned at random."""
    half = 0.5 * mouth + 0.5 * WALL  # wall centre lines at +-half: `mouth` of clear width between them
    close_x = 1.0  # the closed end, 1 m behind the start at the origin (as the bug trap's)
    goal_d = float(rng.uniform(4.0, 6.0))
    pts = np.array([[close_x - depth, half], [close_x, half], [close_x, -half], [close_x - depth, -half]])
    goal = np.array([close_x + goal_d, float(rng.uniform(-1.0, 1.0))])
    a = float(rng.uniform(-math.pi, math.pi))
    yaw = a + math.pi + math.radians(float(rng.uniform(-15.0, 15.0)))
    c, s = math.cos(a), math.sin(a)
    R = np.array([[c, -s], [s, c]])
    pts, goal = pts @ R.T, R @ goal
    allp = np.vstack([pts, goal, [0.0, 0.0]])
    lo, hi = np.floor(allp.min(0) - 3.0), np.ceil(allp.max(0) + 3.0)
    return {"bounds": {"x_min": float(lo[0]), "x_max": float(hi[0]), "y_min": float(lo[1]), "y_max": float(hi[1])},
            "start": {"x": 0.0, "y": 0.0, "yaw_deg": round(math.degrees(math.atan2(math.sin(yaw), math.cos(yaw))), 1)},
            "goal": {"x": round(float(goal[0]), 2), "y": round(float(goal[1]), 2), "radius": GOAL_RADIUS},
            "time_limit": 40.0 + 5.0 * depth,
            "obstacles": [{"type": "wall", "points": [[round(float(x), 3), round(float(y), 3)] for x, y in pts], "thickness": WALL}]}


@dataclass(frozen=True)
class GeneratedMap:
    spec: MapSpec
    text: str  # the YAML as written
    seed: int  # the seed of the draw that was feasible
    attempts: int
    feasibility: Feasibility


def generate(kind: str, level: str | None = None, seed: int = 0, walker: WalkerLimits | None = None, attempts: int = 20,
             name: str | None = None, **params: float | None) -> GeneratedMap:
    """One feasible map of `kind` at `level` (or the parameters given), drawn from `seed`; an
    infeasible draw is redrawn from seed + 1_000_003 x attempt; `InfeasibleError` when `attempts`
    draws all are."""
    walker = walker or WalkerLimits()
    p = level_params(kind, level, **params)
    custom = {k: v for k, v in params.items() if v is not None}
    label = "custom" if custom else (level or "medium")
    name = name or f"{kind}-{label}-s{seed}"
    asked = ", ".join(f"{k} {v:g}" for k, v in p.items())
    if kind == "trap" and p["mouth"] < 2 * walker.body_radius:
        raise InfeasibleError(f"maps generate trap ({asked}): a mouth of {p['mouth']:g} m is narrower than the walker's body "
                              f"(2 x body_radius = {2 * walker.body_radius:g} m)")
    last = Feasibility(False, reason="no attempt")
    for attempt in range(attempts):
        draw_seed = seed + 1_000_003 * attempt
        rng = np.random.default_rng(draw_seed)
        data = _clutter(rng, p["density"], p["gap"], walker) if kind == "clutter" else _trap(rng, p["depth"], p["mouth"], walker)
        n_asked, n_placed = data.pop("_asked", None), data.pop("_placed", None)
        if n_asked is not None and n_placed < n_asked:
            last = Feasibility(False, reason=f"only {n_placed} of {n_asked} obstacles fit {p['gap']:g} m apart")
            continue
        data = {"name": name, "description": f"generated: {kind}, {', '.join(f'{k} {v:g}' for k, v in p.items())}, seed {seed}",
                **data, "body_radius": walker.body_radius}
        try:
            spec = parse_map(data, name)  # the existing loader's checks: the start clear of every obstacle, ...
        except ConfigError as exc:
            last = Feasibility(False, reason=str(exc))
            continue
        last = check_feasible(spec, walker)
        if last.ok:
            flags = "".join(f" --{k} {v:g}" for k, v in custom.items()) + ("" if custom else f" --level {label}")
            return GeneratedMap(spec, _yaml(data, f"--kind {kind}{flags} --seed {seed}", draw_seed, attempt + 1, last, walker),
                                draw_seed, attempt + 1, last)
    raise InfeasibleError(f"maps generate {kind} ({asked}), seed {seed}: none of {attempts} draws is feasible for the "
                          f"walker (last: {last.reason})")


def _yaml(data: dict, flags: str, draw_seed: int, attempts: int, feas: Feasibility, walker: WalkerLimits) -> str:
    assert feas.route_length is not None
    head = [
        f"# Generated by `dishctl maps generate {flags}`",
        f"# (dishctl/planning/mapgen.py; draw {attempts} of the request, numpy seed {draw_seed}). Feasible for the walker:",
        f"# a route of {feas.route_length:.1f} m with turns of radius {walker.radius_left:.2f} m left / "
        f"{walker.radius_right:.2f} m right, keeping body_radius {walker.body_radius} m from every obstacle and the edge.",
    ]
    return "\n".join(head) + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120)


def write(gen: GeneratedMap, out_dir: str | Path, force: bool = False) -> Path:
    """Write the map as <out_dir>/<name>.yaml; an existing different file is kept unless `force`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{gen.spec.name}.yaml"
    if path.exists() and not force and path.read_text() != gen.text:
        raise ConfigError(f"{path}: exists with other content (--force to overwrite)")
    path.write_text(gen.text)
    return path
