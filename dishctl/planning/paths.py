"""A user's path to follow: a YAML or CSV file of waypoints, validated before any simulation, and
the time-indexed reference the trajectory-following reward reads.

Coordinates are the planar root frame of the maps (X = world x, Y = -world z, metres)::

    name: s_curve                 # default: the file's stem
    description: two opposite arcs
    waypoints: [[0, 0], [0.5, 0.1], ...]
    speed: 0.8                    # optional [m/s]; or
    times: [0.0, 0.6, ...]        # optional [s], one per waypoint, increasing (not with speed)

or a CSV with a header `x,y` or `x,y,t`. The reference p_ref(t) runs along the polyline at the
given speed, or through the waypoints at the given times; with neither, at the walker's measured
speed (the stage measures it). Without a map the path is placed rigidly on the walker (its first
waypoint on the walker's root, its first segment along the walker's heading); with a map it stays
in the map's frame and the walker starts at its first waypoint.

`load_path` resolves a bare name against `configs/paths/` (as maps resolve in configs/maps/) and
turns every problem with the file into a `ConfigError` naming the file and the field;
`check_path` refuses (`InfeasibleError`, one line) a path the walker cannot follow (a turn tighter
than the tightest it can make, a point outside the map or inside an obstacle) and warns where the
task is only hard (a turn that needs |h| > 1, a body-radius brush with an obstacle).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import yaml
from pydantic import Field, ValidationError, model_validator

from dishctl._base import StrictModel
from dishctl.errors import ConfigError, InfeasibleError
from dishctl.planning.maps import MapSpec
from dishctl.planning.walker import WalkerLimits

#: Where bare path names are looked up (the repository's configs/paths/).
PATHS_DIR = Path(__file__).resolve().parents[2] / "configs" / "paths"
SUFFIXES = (".yaml", ".yml", ".csv")
TURN_WINDOW_M = 0.5  # the turn radius at s is that of the circle through the path at s - w, s, s + w
RESAMPLE_M = 0.05  # arc-length spacing of the checks


class PathSpec(StrictModel):
    """A path to follow: waypoints, optionally with their times or a speed."""

    name: str = Field("path", description="Path name (artifact and reports).")
    description: str = Field("", description="Free text.")
    waypoints: list[tuple[float, float]] = Field(min_length=2, description="Polyline vertices (X, Y) [m].")
    times: list[float] | None = Field(None, description="Time [s] of each waypoint, increasing; the reference runs through them.")
    speed: float | None = Field(None, gt=0, le=10, description="Speed [m/s] along the polyline; None: the walker's measured speed.")

    @model_validator(mode="after")
    def _consistent(self):
        if self.times is not None:
            if self.speed is not None:
                raise ValueError("times and speed: give one of them (times fix the speed)")
            if len(self.times) != len(self.waypoints):
                raise ValueError(f"times: {len(self.times)} values for {len(self.waypoints)} waypoints")
            bad = [i for i in range(1, len(self.times)) if not self.times[i] > self.times[i - 1]]
            if bad:
                raise ValueError(f"times: not increasing at index {bad[0]} ({self.times[bad[0] - 1]} -> {self.times[bad[0]]})")
        if self.length <= 1e-6:
            raise ValueError("waypoints: the path has no length")
        return self

    @property
    def points(self) -> np.ndarray:
        """(N, 2) waypoints."""
        return np.asarray(self.waypoints, dtype=np.float64)

    @property
    def length(self) -> float:
        return float(arc_length(self.points)[-1])

    def start_pose(self) -> np.ndarray:
        """(3,) the first waypoint and the heading of the path's first non-zero segment."""
        p = self.points
        d = np.diff(p, axis=0)
        i = int(np.flatnonzero(np.linalg.norm(d, axis=1) > 1e-9)[0])
        return np.array([p[0, 0], p[0, 1], math.atan2(d[i, 1], d[i, 0])])


def arc_length(p: np.ndarray) -> np.ndarray:
    """(N,) cumulative length along the polyline p (N, 2), from 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def resample(p: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """(s (M,), points (M, 2)): the polyline p (N, 2) every ds metres of arc length, ends included."""
    s = arc_length(p)
    q = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / ds)) + 1))
    return q, np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=1)


def reference(spec: PathSpec, speed: float | None, dt: float = 0.1) -> tuple[np.ndarray, float]:
    """(p_ref (R, 2) sampled every dt from t = 0, duration [s]): through the waypoints at their
    times, else along the polyline at `speed` [m/s] (the spec's own speed before it)."""
    p = spec.points
    if spec.times is not None:
        t = np.asarray(spec.times, dtype=np.float64) - spec.times[0]
        duration = float(t[-1])
        q = np.arange(int(math.floor(duration / dt + 1e-9)) + 1) * dt
        return np.stack([np.interp(q, t, p[:, 0]), np.interp(q, t, p[:, 1])], axis=1), duration
    v = speed if speed is not None else spec.speed
    if v is None or v <= 0:
        raise ValueError("reference: a path without times needs a speed")
    s = arc_length(p)
    duration = float(s[-1] / v)
    q = np.minimum(np.arange(int(math.ceil(duration / dt - 1e-9)) + 1) * dt * v, s[-1])
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=1), duration


def place(ref: np.ndarray, path_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The reference (R, 2) moved rigidly so that `path_pose` (X, Y, yaw) lands on `pose`."""
    a = float(pose[2] - path_pose[2])
    c, s = math.cos(a), math.sin(a)
    d = ref - path_pose[:2]
    return np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], axis=1) + np.asarray(pose[:2])


def turn_radii(p: np.ndarray, window: float = TURN_WINDOW_M, ds: float = RESAMPLE_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s (M,), points (M, 2), signed radius (M,)) along the polyline: at each resampled point, the
    radius of the circle through the path `window` metres before, at and after it (+ = left turn,
    inf = straight, or too near an end to tell). A polyline corner of angle a reads as a circle of
    window / (2 sin(a / 2)) (90 degrees: 0.35 m)."""
    s, q = resample(p, ds)
    w = max(1, int(round(window / ds)))
    r = np.full(len(q), np.inf)
    if len(q) > 2 * w:
        a, b, c = q[: -2 * w], q[w:-w], q[2 * w :]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        den = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1)
        k = np.where(den > 1e-12, 2.0 * cross / np.maximum(den, 1e-12), 0.0)  # signed curvature [1/m]
        with np.errstate(divide="ignore"):
            r[w:-w] = np.where(np.abs(k) > 1e-9, 1.0 / k, np.inf)
    return s, q, r


def check_path(spec: PathSpec, walker: WalkerLimits, source: str, world: MapSpec | None = None) -> list[str]:
    """Refuse (`InfeasibleError`) what the walker cannot follow; return warnings where it is only
    hard. Turns: tighter than `walker.radius(side, hard=True)` is an error, tighter than the |h| = 1
    radius a warning. With a map `world` (the path in its frame): a point outside the bounds or
    inside an obstacle is an error, one within body_radius of an obstacle a warning."""
    import torch

    warnings: list[str] = []
    s, q, r = turn_radii(spec.points)
    for left, side in ((True, "left"), (False, "right")):
        mask = (r > 0) if left else (r < 0)
        if not mask.any():
            continue
        i = int(np.flatnonzero(mask)[np.argmin(np.abs(r[mask]))])
        tight, where = abs(float(r[i])), f"at ({q[i, 0]:.2f}, {q[i, 1]:.2f}), {s[i]:.2f} m along"
        if tight < walker.radius(left, hard=True):
            raise InfeasibleError(
                f"{source}: the path turns {side} with radius {tight:.2f} m {where}, tighter than the walker can turn "
                f"({walker.radius(left, hard=True):.2f} m at its tightest; {walker.radius(left):.2f} m at |h| = 1): "
                f"round that corner to at least {walker.radius(left):.2f} m")
        if tight < walker.radius(left):
            warnings.append(f"{source}: the {side} turn {where} (radius {tight:.2f} m) is tighter than the walker's "
                            f"{walker.radius(left):.2f} m at |h| = 1: it needs |h| > 1, beyond the training clips")
    if world is not None:
        b = world.bounds
        out = ~((q[:, 0] >= b.x_min) & (q[:, 0] <= b.x_max) & (q[:, 1] >= b.y_min) & (q[:, 1] <= b.y_max))
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise InfeasibleError(f"{source}: the point ({q[i, 0]:.2f}, {q[i, 1]:.2f}) {s[i]:.2f} m along lies outside map "
                                  f"{world.name!r} (x [{b.x_min}, {b.x_max}], y [{b.y_min}, {b.y_max}])")
        geo = world.obstacle_set()
        if geo.n:
            d = geo.distances(torch.as_tensor(q, dtype=torch.float32)).numpy()  # (M, n_obstacles)
            near = d.min(axis=1)
            i = int(np.argmin(near))
            label = geo.labels[int(np.argmin(d[i]))]
            where = f"({q[i, 0]:.2f}, {q[i, 1]:.2f}) {s[i]:.2f} m along"
            if near[i] < 0:
                raise InfeasibleError(f"{source}: the point {where} lies inside obstacles[{label}] of map {world.name!r}")
            if near[i] < world.body_radius:
                warnings.append(f"{source}: the path passes {near[i]:.2f} m from obstacles[{label}] at {where}, within "
                                f"the map's body_radius {world.body_radius} m: expect contact")
    return warnings


def pace_warning(ref_speed: float, walker_speed: float, source: str, tolerance: float = 0.2) -> str | None:
    """A warning when the reference runs more than `tolerance` faster or slower than the walker
    walks: h only steers, so ref-true then grows along the path (cross-track does not)."""
    if walker_speed <= 0 or abs(ref_speed / walker_speed - 1.0) <= tolerance:
        return None
    return (f"{source}: the reference runs at {ref_speed:.2f} m/s, the walker at {walker_speed:.2f} m/s: h only steers, "
            f"so the walker falls {'behind' if ref_speed > walker_speed else 'ahead'} (ref-true grows; cross-track does not)")


def resolve_path_file(name: str | Path, paths_dir: Path | None = None) -> Path:
    """A path that exists is used as is; a bare name is looked up in `paths_dir` (default
    configs/paths/), with .yaml, .yml or .csv appended when missing."""
    p = Path(name)
    if p.is_file():
        return p
    d = Path(paths_dir) if paths_dir is not None else PATHS_DIR
    for cand in (d / p.name, *(d / f"{p.name}{ext}" for ext in SUFFIXES)):
        if cand.is_file():
            return cand
    raise ConfigError(f"path '{name}': no such file, and not found in {d} (as {p.name}, {p.name}.yaml, {p.name}.csv)")


def _read_csv(path: Path, text: str) -> dict:
    rows = list(csv.reader(line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")))
    if not rows:
        raise ConfigError(f"{path}: empty CSV (expected a header x,y or x,y,t and one row per waypoint)")
    header = [h.strip().lower() for h in rows[0]]
    if header not in (["x", "y"], ["x", "y", "t"]):
        raise ConfigError(f"{path}: line 1: header {','.join(rows[0])!r}, expected 'x,y' or 'x,y,t'")
    pts, times = [], []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ConfigError(f"{path}: line {n}: {len(row)} values, expected {len(header)} ({','.join(header)})")
        try:
            vals = [float(v) for v in row]
        except ValueError:
            raise ConfigError(f"{path}: line {n}: not a number in {','.join(row)!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"{path}: line {n}: values must be finite")
        pts.append((vals[0], vals[1]))
        if len(vals) == 3:
            times.append(vals[2])
    return {"waypoints": pts, **({"times": times} if header[-1] == "t" else {})}


def parse_path(data: object, source: str = "<path>") -> PathSpec:
    """Validate an already-parsed mapping into a `PathSpec`; errors name `source` and the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a path must be a YAML mapping at top level, got {type(data).__name__}")
    try:
        return PathSpec.model_validate(data)
    except ValidationError as err:
        parts = []
        for e in err.errors():
            loc = ".".join(str(x) for x in e["loc"])
            msg = e["msg"].removeprefix("Value error, ")
            parts.append(f"{loc}: {msg}" if loc else msg)
        raise ConfigError(f"{source}: " + "; ".join(parts)) from None


def load_path(name: str | Path, paths_dir: Path | None = None) -> PathSpec:
    """Resolve, read (YAML with the safe loader, or CSV) and validate a path file."""
    path = resolve_path_file(name, paths_dir)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read path ({getattr(err, 'strerror', None) or err})") from None
    if path.suffix.lower() == ".csv":
        data: object = _read_csv(path, text)
    else:
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            raise ConfigError(f"{path}: malformed YAML{where}: {getattr(err, 'problem', None) or err}") from None
    spec = parse_path(data, str(path))
    if spec.name == "path":
        spec = spec.model_copy(update={"name": path.stem})
    return spec
