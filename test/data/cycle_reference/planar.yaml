surrogate:
  holdout_poses: 0
  loads_n:
  - 10.0
  - 1010.0
  - 2010.0
  - 3010.0
  points: 40
  workers: 1
