"""Navigation maps: a YAML format with a pydantic schema, validated before any simulation.

Coordinates are the planar root frame of the project: X = world x, Y = -world z (metres), yaw
counter-clockwise from +X seen from above, given in degrees in the YAML (`yaw_deg`).

    name: bugtrap
    bounds: {x_min: -6, x_max: 9, y_min: -6, y_max: 6}
    start: {x: 0.0, y: 0.0, yaw_deg: 180}
    goal: {x: 6.0, y: 0.0, radius: 0.5}
    time_limit: 40.0
    body_radius: 0.3
    obstacles:
      - {type: wall, points: [[-2, 1], [1, 1], [1, -1], [-2, -1]], thickness: 0.1}
      - {type: box, center: [3, 2], size: [1.0, 0.5], yaw_deg: 30}
      - {type: cylinder, center: [4, -2], radius: 0.4}

`load_map` resolves a bare name against `configs/maps/`, reads with `yaml.safe_load`, and turns
every problem (missing file, malformed YAML, unknown or bad field, start overlapping an obstacle,
goal outside the bounds, ...) into a `ConfigError` naming the file and the field.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, Union

import numpy as np
import torch
import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from dishctl._base import StrictModel
from dishctl.errors import ConfigError
from dishctl.planning.geometry import Bounds2D, ObstacleSet

#: Where bare map names are looked up (the repository's configs/maps/).
MAPS_DIR = Path(__file__).resolve().parents[2] / "configs" / "maps"

Point = tuple[float, float]
# An oriented box in the plane: centre X, Y, full extents lx (along its own X), ly, yaw [rad].
PlanarBox = tuple[float, float, float, float, float]


class _ObstacleBase(StrictModel):
    """What every obstacle type offers: its planar geometry (boxes and circles, for the planner's
    signed distances), its static pybullet bodies, and its drawing on a top-down plot."""

    height: float = Field(1.0, gt=0, description="Height [m] (scene only).")
    if TYPE_CHECKING:  # every subclass declares its `type` discriminator (a Literal field); not a field here
        type: str

    def boxes(self) -> list[PlanarBox]:
        return []

    def circles(self) -> list[tuple[float, float, float]]:
        """(X, Y, radius) of each circle."""
        return []

    def label(self) -> str:
        return str(self.type)

    def build(self, client: int) -> list[int]:
        """Create the obstacle as static pybullet bodies in `client`; returns their ids."""
        from dishctl.planning.bodies import static_box, static_cylinder  # pybullet only when a scene is built

        return ([static_box(client, X, Y, yaw, lx, ly, self.height) for X, Y, lx, ly, yaw in self.boxes()]
                + [static_cylinder(client, X, Y, r, self.height) for X, Y, r in self.circles()])

    def draw(self, ax, inflate: float) -> None:  # noqa: ANN001  (a matplotlib Axes)
        """The obstacle, and dashed its inflation by the body radius where that is drawn."""
        raise NotImplementedError


class BoundsSpec(StrictModel):
    """Axis-aligned arena in (X, Y), metres."""

    x_min: float = Field(ge=-1e4, le=1e4, description="Smallest X [m] (within 10 km).")
    x_max: float = Field(ge=-1e4, le=1e4, description="Largest X [m] (within 10 km).")
    y_min: float = Field(ge=-1e4, le=1e4, description="Smallest Y [m] (within 10 km).")
    y_max: float = Field(ge=-1e4, le=1e4, description="Largest Y [m] (within 10 km).")

    @model_validator(mode="after")
    def _ordered(self):
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError("bounds need x_min < x_max and y_min < y_max")
        return self

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.x_min + margin <= x <= self.x_max - margin) and (self.y_min + margin <= y <= self.y_max - margin)


class StartSpec(StrictModel):
    """Initial planar pose of the humanoid's root."""

    x: float = Field(description="Start X [m].")
    y: float = Field(description="Start Y [m].")
    yaw_deg: float = Field(0.0, description="Start heading, degrees CCW from +X.")

    @property
    def pose(self) -> np.ndarray:
        """(3,) X, Y, yaw [rad]."""
        return np.array([self.x, self.y, math.radians(self.yaw_deg)])


class GoalSpec(StrictModel):
    """Goal disc: reached when the root is within `radius` of (x, y)."""

    x: float = Field(description="Goal X [m].")
    y: float = Field(description="Goal Y [m].")
    radius: float = Field(0.5, gt=0, description="Goal radius [m].")


class BoxObstacle(_ObstacleBase):
    """A box standing on the ground, rotated by yaw about the vertical."""

    type: Literal["box"]
    center: Point = Field(description="Centre (X, Y) [m].")
    size: Point = Field(description="Full extents along its own X and Y axes [m].")
    yaw_deg: float = Field(0.0, description="Rotation, degrees CCW.")

    def boxes(self) -> list[PlanarBox]:
        return [(*self.center, self.size[0], self.size[1], math.radians(self.yaw_deg))]

    def draw(self, ax, inflate: float) -> None:  # noqa: ANN001
        from matplotlib import patches
        from matplotlib.transforms import Affine2D

        lx, ly = self.size
        r = patches.Rectangle((-lx / 2, -ly / 2), lx, ly, color="0.35")
        r.set_transform(Affine2D().rotate_deg(self.yaw_deg).translate(*self.center) + ax.transData)
        ax.add_patch(r)

    @field_validator("size")
    @classmethod
    def _positive(cls, v):
        if min(v) <= 0:
            raise ValueError("box size must be positive")
        return v


class CylinderObstacle(_ObstacleBase):
    """A vertical cylinder (a circle in the plane)."""

    type: Literal["cylinder", "circle"]
    center: Point = Field(description="Centre (X, Y) [m].")
    radius: float = Field(gt=0, description="Radius [m].")

    def circles(self) -> list[tuple[float, float, float]]:
        return [(*self.center, self.radius)]

    def draw(self, ax, inflate: float) -> None:  # noqa: ANN001
        from matplotlib import patches

        ax.add_patch(patches.Circle(self.center, self.radius, color="0.35"))
        ax.add_patch(patches.Circle(self.center, self.radius + inflate, fill=False, ec="0.6", ls="--", lw=0.7))


class WallObstacle(_ObstacleBase):
    """A polyline of thin walls, one wall per consecutive pair of points."""

    type: Literal["wall"]
    points: list[Point] = Field(min_length=2, description="Polyline vertices (X, Y) [m].")
    thickness: float = Field(0.1, gt=0, description="Wall thickness [m].")

    def boxes(self) -> list[PlanarBox]:
        """One box per segment, extended by half the thickness at both ends so corners close."""
        out = []
        for (x0, y0), (x1, y1) in zip(self.points[:-1], self.points[1:]):
            length = math.hypot(x1 - x0, y1 - y0)
            out.append(((x0 + x1) / 2, (y0 + y1) / 2, length + self.thickness, self.thickness, math.atan2(y1 - y0, x1 - x0)))
        return out

    def draw(self, ax, inflate: float) -> None:  # noqa: ANN001
        xs, ys = zip(*self.points)
        ax.plot(xs, ys, color="0.35", lw=max(2.0, 40 * self.thickness), solid_capstyle="butt")


Obstacle = Annotated[Union[BoxObstacle, CylinderObstacle, WallObstacle], Field(discriminator="type")]


class MapSpec(StrictModel):
    """A navigation task: arena, start pose, goal and obstacles (App. "Navigation Tasks")."""

    name: str = Field("map", description="Map name (used in reports).")
    description: str = Field("", description="Free text.")
    bounds: BoundsSpec = Field(description="Arena bounds.")
    start: StartSpec = Field(description="Start pose.")
    goal: GoalSpec = Field(description="Goal position and radius.")
    obstacles: list[Obstacle] = Field(default_factory=list, description="Obstacles.")
    time_limit: float = Field(60.0, gt=0, description="Episode time limit [s].")
    body_radius: float = Field(0.3, ge=0, description="Obstacles are inflated by this radius for collision tests [m].")

    @model_validator(mode="after")
    def _consistent(self):
        b = self.bounds
        if not b.contains(self.goal.x, self.goal.y):
            raise ValueError(
                f"goal: ({self.goal.x}, {self.goal.y}) lies outside the bounds "
                f"x [{b.x_min}, {b.x_max}], y [{b.y_min}, {b.y_max}]"
            )
        if not b.contains(self.start.x, self.start.y, margin=self.body_radius):
            raise ValueError(
                f"start: ({self.start.x}, {self.start.y}) lies outside the bounds (less body_radius "
                f"{self.body_radius} m)"
            )
        geo = self.obstacle_set()
        if geo.n:
            d_start = geo.distances(torch.tensor([[self.start.x, self.start.y]]))[0]
            i = int(torch.argmin(d_start))
            if float(d_start[i]) < self.body_radius:
                raise ValueError(
                    f"start: ({self.start.x}, {self.start.y}) overlaps obstacles[{geo.labels[i]}] "
                    f"(clearance {float(d_start[i]):.3f} m < body_radius {self.body_radius} m)"
                )
            d_goal = geo.distances(torch.tensor([[self.goal.x, self.goal.y]]))[0]
            i = int(torch.argmin(d_goal))
            if float(d_goal[i]) < 0.0:
                raise ValueError(f"goal: ({self.goal.x}, {self.goal.y}) lies inside obstacles[{geo.labels[i]}]")
        return self

    def obstacle_set(self) -> ObstacleSet:
        """Pack the obstacles for batched signed distances (labels are `index:type`). Boxes and
        wall segments become oriented boxes, cylinders circles."""
        circles: list[list[float]] = []
        boxes: list[list[float]] = []
        lc: list[str] = []
        lb: list[str] = []
        for j, ob in enumerate(self.obstacles):
            # exactly the bodies the scene creates (`_ObstacleBase.build`)
            for X, Y, r in ob.circles():
                circles.append([X, Y, r])
                lc.append(f"{j}:{ob.label()}")
            for X, Y, lx, ly, yaw in ob.boxes():
                boxes.append([X, Y, lx / 2, ly / 2, yaw])
                lb.append(f"{j}:{ob.label()}")

        def pack(rows, width):
            return torch.tensor(rows, dtype=torch.float32) if rows else torch.zeros(0, width)

        return ObstacleSet(pack(circles, 3), pack(boxes, 5), pack([], 5), lc + lb)

    def bounds2d(self) -> Bounds2D:
        b = self.bounds
        return Bounds2D(b.x_min, b.x_max, b.y_min, b.y_max)

    @property
    def goal_xy(self) -> np.ndarray:
        return np.array([self.goal.x, self.goal.y])


def resolve_map_path(name: str | Path, maps_dir: Path | None = None) -> Path:
    """A path that exists is used as is; a bare name is looked up in `maps_dir` (default
    configs/maps/), with `.yaml` appended when missing."""
    p = Path(name)
    if p.is_file():
        return p
    d = Path(maps_dir) if maps_dir is not None else MAPS_DIR
    for cand in (d / p.name, d / f"{p.name}.yaml", d / f"{p.name}.yml"):
        if cand.is_file():
            return cand
    raise ConfigError(f"map '{name}': no such file, and not found in {d} (as {p.name}, {p.name}.yaml)")


def _format_validation(source: str, err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"] if not (isinstance(x, str) and x in ("box", "cylinder", "circle", "wall")))
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return f"{source}: " + "; ".join(parts)


def parse_map(data: object, source: str = "<map>") -> MapSpec:
    """Validate an already-parsed mapping into a `MapSpec`; errors name `source` and the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a map must be a YAML mapping at top level, got {type(data).__name__}")
    try:
        return MapSpec.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation(source, err)) from None


def load_map(name: str | Path, maps_dir: Path | None = None) -> MapSpec:
    """Resolve, read (safe YAML loader) and validate a map file."""
    path = resolve_map_path(name, maps_dir)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read map ({err.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        where = ""
        mark = getattr(err, "problem_mark", None)
        if mark is not None:
            where = f" at line {mark.line + 1}, column {mark.column + 1}"
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{path}: malformed YAML{where}: {problem}") from None
    spec = parse_map(data, str(path))
    if spec.name == "map":
        spec = spec.model_copy(update={"name": path.stem})
    return spec
