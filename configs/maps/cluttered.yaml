# Cluttered field (paper Fig. "planning"): cylinders and rotated boxes between start and goal.
# Planar frame: X = world x, Y = -world z, metres; yaw in degrees CCW from +X seen from above.
name: cluttered
description: Cylinders and rotated boxes between start and goal; several gaps of 1.2-2 m.
bounds: {x_min: -2.0, x_max: 12.0, y_min: -5.0, y_max: 5.0}
start: {x: 0.0, y: 0.0, yaw_deg: 0.0}
goal: {x: 10.0, y: 0.5, radius: 0.5}
time_limit: 40.0
body_radius: 0.45   # the humanoid's reach from its root: see bugtrap.yaml
obstacles:
  - {type: cylinder, center: [2.5, 0.2], radius: 0.4}
  - {type: cylinder, center: [3.0, -2.2], radius: 0.5}
  - {type: box, center: [3.5, 2.3], size: [1.2, 0.6], yaw_deg: 30.0}
  - {type: cylinder, center: [5.0, 1.2], radius: 0.45}
  - {type: box, center: [5.2, -1.0], size: [1.0, 0.8], yaw_deg: -20.0}
  - {type: cylinder, center: [6.8, -0.1], radius: 0.5}
  - {type: cylinder, center: [7.2, 2.6], radius: 0.4}
  - {type: box, center: [7.5, -2.6], size: [1.4, 0.5], yaw_deg: 45.0}
  - {type: cylinder, center: [8.6, 1.3], radius: 0.35}
  - {type: wall, points: [[8.8, -1.0], [9.3, -1.6]], thickness: 0.15}
