# Bug trap (paper Fig. "planning"): a U-shaped trap whose opening faces AWAY from the goal, with
# the character starting inside it. Planar frame: X = world x, Y = -world z, metres; yaw in
# degrees CCW from +X seen from above.
#
# The corridor inside the U is 2 m wide: narrower than a walking U-turn of the humanoid (turn
# radius about 0.9 m/s / 0.8 rad/s = 1.1 m, plus the 0.3 m body radius needs 2.9 m), so the only
# way to the goal is to walk out through the opening, away from the goal, and around an arm.
# Turning toward the goal inside the trap (what a greedy, one-step planner does) ends in a wall.
name: bugtrap
description: U-shaped trap open away from the goal; start inside, facing the opening.
bounds: {x_min: -7.0, x_max: 9.0, y_min: -6.0, y_max: 6.0}
start: {x: 0.0, y: 0.0, yaw_deg: 180.0}
goal: {x: 6.0, y: 0.0, radius: 0.5}
time_limit: 40.0
body_radius: 0.3
obstacles:
  # the U: upper arm, closed end (toward the goal), lower arm; open toward -X
  - type: wall
    points: [[-2.5, 1.0], [1.0, 1.0], [1.0, -1.0], [-2.5, -1.0]]
    thickness: 0.1
    height: 1.0
