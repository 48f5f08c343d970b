dynamics:
  cycle_s: 0.5
  dof: 6
surrogate:
  workers: 1
surrogate6:
  design: lhs
  holdout_poses: 0
  kriging:
    starts: 1
    trend_degree: 2
  points: 60
