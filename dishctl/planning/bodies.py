"""Static pybullet bodies placed in the planar frame: boxes and cylinders standing on the ground,
for a map's obstacles and its goal marker.

World is y-up (pybullet DeepMimic port): planar (X, Y) is world (x, -z), height is +y, and a yaw
about +y is counter-clockwise seen from above. Bodies have mass 0 (static)."""

from __future__ import annotations

import math

import pybullet as pb

GREY = [0.55, 0.55, 0.6, 1.0]


def _yaw_quat(yaw: float) -> list[float]:
    """Rotation about world +y by yaw (xyzw)."""
    return [0.0, math.sin(0.5 * yaw), 0.0, math.cos(0.5 * yaw)]


def _world(X: float, Y: float, height: float) -> list[float]:
    return [float(X), float(height), -float(Y)]


def static_box(client: int, X: float, Y: float, yaw: float, lx: float, ly: float, height: float, rgba=GREY) -> int:
    """A static box of full extents lx (along its planar X), ly (planar Y), `height` (up)."""
    half = [0.5 * lx, 0.5 * height, 0.5 * ly]
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    return pb.createMultiBody(0.0, col, vis, _world(X, Y, 0.5 * height), _yaw_quat(yaw), physicsClientId=client)


def static_cylinder(client: int, X: float, Y: float, r: float, height: float, rgba=GREY, collide: bool = True) -> int:
    # pybullet cylinders run along their local z: turn local z onto world +y
    q = pb.getQuaternionFromEuler([-0.5 * math.pi, 0.0, 0.0])
    col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=height, physicsClientId=client) if collide else -1
    vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=height, rgbaColor=rgba, physicsClientId=client)
    return pb.createMultiBody(0.0, col, vis, _world(X, Y, 0.5 * height), q, physicsClientId=client)
