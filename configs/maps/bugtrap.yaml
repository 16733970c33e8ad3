# Bug trap (paper Fig. "planning"): a U-shaped trap whose opening faces AWAY from the goal, with
# the character starting inside it. Planar frame: X = world x, Y = -world z, metres; yaw in
# degrees CCW from +X seen from above.
#
# Sized for the humanoid (issue 14). Body: `python -m tools.body_footprint --policy
# artifacts/reference/iter-1/imitate` (every link's collision AABB each control step, 4 x 10 s per
# h in -1.5 ... 1.5): the body reaches 0.42 m from the root on average, 0.42 m across the heading and
# 0.48 m along it (95th percentiles), so obstacles are inflated by body_radius = 0.45 m (it was 0.3,
# and the planner let the root pass 0.3 m from a wall: the arms hit it and the walker fell).
# Turning: `python -m tools.turning_radius --policy artifacts/reference/iter-1/imitate --commands -1.5
# -1 -0.5 0.5 1 1.5 --episodes 6 --seconds 20`: the tightest turn within the planner's range
# (|h| <= u_bound = 1.5) is the left turn at h = -1.5, radius 0.60 m at 0.76 m/s (72 deg/s); at
# |h| = 1, 0.89 m (left) and 1.44 m (right). A U-turn needs 2 r + 2 x 0.45 = 2.10 m (2.68 m at
# |h| = 1). The corridor's clear width is 2.0 m (walls at y = +-1.05, 0.1 m thick): too narrow to
# turn round inside at any command the planner may give, and 1.1 m of free width for the body's
# centre to walk out straight. So the only way to the goal is out through the opening, away from
# the goal, and around an arm; turning toward the goal inside the trap (what a greedy, one-step
# planner does) ends in a wall. For the analytic unicycle of tests/test_planning_tasks.py (0.9 m/s,
# 0.8 rad/s: r = 1.1 m) it is a trap all the more.
name: bugtrap
description: U-shaped trap open away from the goal; start inside, facing the opening.
bounds: {x_min: -7.0, x_max: 9.0, y_min: -6.0, y_max: 6.0}
start: {x: 0.0, y: 0.0, yaw_deg: 180.0}
goal: {x: 6.0, y: 0.0, radius: 0.5}
time_limit: 40.0
body_radius: 0.45
obstacles:
  # the U: upper arm, closed end (toward the goal), lower arm; open toward -X
  - type: wall
    points: [[-2.5, 1.05], [1.0, 1.05], [1.0, -1.05], [-2.5, -1.05]]
    thickness: 0.1
    height: 1.0
