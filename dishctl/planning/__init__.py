"""Planning with an internal model (paper Sec. 3.3 / 4): the particle-filter planner (Algorithm 1),
task rewards, navigation maps, the receding-horizon hierarchical controller, and the
trajectory-following / navigation evaluations.

    config      PlannerConfig, ControllerConfig, EvaluateConfig, NavigateConfig
    planner     ParticlePlanner.plan(x_hist, pose, reward) -> Plan
    rewards     TrackingReward, GoalDistanceReward, CollisionPenalty, GoalReachedBonus, navigation_reward
    geometry    ObstacleSet (batched planar signed distances), Bounds2D
    maps        MapSpec, load_map (YAML, validated; bare names from configs/maps/)
    controller  HierarchicalController.run(plant, reward, duration) -> EpisodeResult
    scene       obstacles as pybullet bodies, HumanoidPlant (env + pi(a|s,h))
    analytic    UnicycleModel (an InternalModel of known dynamics), UnicyclePlant
    evaluate    Table Comp1 / Comp2 metrics, reports and plots
    navigate    navigation metrics, reports and the top-down plot
"""
