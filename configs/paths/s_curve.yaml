# S-curve: 1 m straight, a left arc of radius 2.0 m through 90 degrees, a right arc of radius 2.0 m
# through 90 degrees, 1 m straight (8.3 m; at the walker's 0.80 m/s about 10.4 s). Planar frame of
# the maps (X = world x, Y = -world z, metres). Without a map the path is placed on the walker: its
# first waypoint on the root, its first segment along the heading. 2.0 m is well above the walker's
# turning radii at |h| = 1 (0.85 m left, 1.12 m right; dishctl/planning/walker.py): a turn the
# walker makes at |h| of about 0.4 to 0.6. No speed: the reference runs at the walker's measured pace.
name: s_curve
description: left then right arc of radius 2 m, 90 degrees each, between two 1 m straights
waypoints:
  - [0.000, 0.000]
  - [1.000, 0.000]
  - [1.261, 0.017]
  - [1.518, 0.068]
  - [1.765, 0.152]
  - [2.000, 0.268]
  - [2.218, 0.413]
  - [2.414, 0.586]
  - [2.587, 0.782]
  - [2.732, 1.000]
  - [2.848, 1.235]
  - [2.932, 1.482]
  - [2.983, 1.739]
  - [3.000, 2.000]
  - [3.017, 2.261]
  - [3.068, 2.518]
  - [3.152, 2.765]
  - [3.268, 3.000]
  - [3.413, 3.218]
  - [3.586, 3.414]
  - [3.782, 3.587]
  - [4.000, 3.732]
  - [4.235, 3.848]
  - [4.482, 3.932]
  - [4.739, 3.983]
  - [5.000, 4.000]
  - [6.000, 4.000]
