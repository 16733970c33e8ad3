"""Planar obstacle geometry as batched signed distances, in the (X, Y) plane of the root path.

Obstacles are packed into three tensors (circles, oriented boxes, wall segments) so a signed
distance for all N particles against all obstacles is a handful of broadcast operations, with no
Python loop over particles or obstacles. Positive distance = outside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def _as_tensor(p, device=None) -> torch.Tensor:
    if isinstance(p, torch.Tensor):
        return p.to(dtype=torch.float32, device=device) if device is not None else p.float()
    return torch.as_tensor(np.asarray(p, dtype=np.float32), device=device)


@dataclass
class ObstacleSet:
    """Packed obstacles.

    circles: (Mc, 3) rows (cx, cy, r).
    boxes: (Mb, 5) rows (cx, cy, half_x, half_y, yaw) with yaw in radians, CCW from +X.
    segments: (Ms, 5) rows (x0, y0, x1, y1, half_thickness) (polyline walls, one row per segment).
    labels: one name per obstacle in the order circles, boxes, segments (for messages).
    """

    circles: torch.Tensor
    boxes: torch.Tensor
    segments: torch.Tensor
    labels: list[str]

    @classmethod
    def empty(cls) -> "ObstacleSet":
        return cls(torch.zeros(0, 3), torch.zeros(0, 5), torch.zeros(0, 5), [])

    def to(self, device) -> "ObstacleSet":
        return ObstacleSet(self.circles.to(device), self.boxes.to(device), self.segments.to(device), self.labels)

    @property
    def n(self) -> int:
        return self.circles.shape[0] + self.boxes.shape[0] + self.segments.shape[0]

    def __post_init__(self):
        # Derived per-obstacle constants, computed once: distances() runs every plan step.
        b, s = self.boxes, self.segments
        self._box_cs = torch.stack([torch.cos(b[:, 4]), torch.sin(b[:, 4])], dim=1)  # (Mb, 2)
        self._seg_ab = s[:, 2:4] - s[:, 0:2]  # (Ms, 2)
        self._seg_inv_len2 = 1.0 / (self._seg_ab**2).sum(-1).clamp(min=1e-12)  # (Ms,)

    def distances(self, p: torch.Tensor) -> torch.Tensor:
        """Signed distance of every point to every obstacle: p (N, 2) -> (N, M)."""
        p = _as_tensor(p, self.circles.device)
        out = []
        if self.circles.shape[0]:
            c = self.circles
            d = p[:, None, :] - c[None, :, :2]  # (N, Mc, 2)
            out.append(torch.linalg.vector_norm(d, dim=-1) - c[:, 2])
        if self.boxes.shape[0]:
            b, cs = self.boxes, self._box_cs
            d = p[:, None, :] - b[None, :, :2]  # (N, Mb, 2)
            # rotate into the box frame (by -yaw)
            lx = d[..., 0] * cs[:, 0] + d[..., 1] * cs[:, 1]
            ly = d[..., 1] * cs[:, 0] - d[..., 0] * cs[:, 1]
            qx = lx.abs() - b[:, 2]
            qy = ly.abs() - b[:, 3]
            outside = torch.sqrt(qx.clamp(min=0) ** 2 + qy.clamp(min=0) ** 2)
            out.append(outside + torch.maximum(qx, qy).clamp(max=0))
        if self.segments.shape[0]:
            s, ab = self.segments, self._seg_ab
            ap = p[:, None, :] - s[:, 0:2]  # (N, Ms, 2)
            t = ((ap * ab).sum(-1) * self._seg_inv_len2).clamp(0.0, 1.0)  # (N, Ms)
            out.append(torch.linalg.vector_norm(ap - t[..., None] * ab, dim=-1) - s[:, 4])
        if not out:
            return torch.full((p.shape[0], 0), float("inf"), device=p.device)
        return out[0] if len(out) == 1 else torch.cat(out, dim=1)

    def distance(self, p: torch.Tensor) -> torch.Tensor:
        """Signed distance to the nearest obstacle surface: p (N, 2) -> (N,); +inf without obstacles."""
        d = self.distances(p)
        if d.shape[1] == 0:
            return torch.full((d.shape[0],), float("inf"), device=d.device)
        return d.min(dim=1).values


@dataclass
class Bounds2D:
    """Axis-aligned rectangle [x_min, x_max] x [y_min, y_max]."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def inside_distance(self, p: torch.Tensor) -> torch.Tensor:
        """Distance to the nearest edge, positive inside: p (N, 2) -> (N,)."""
        p = _as_tensor(p)
        return torch.stack(
            [p[:, 0] - self.x_min, self.x_max - p[:, 0], p[:, 1] - self.y_min, self.y_max - p[:, 1]], dim=1
        ).min(dim=1).values
