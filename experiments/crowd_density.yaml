# Crowd density: an open 8 m x 6 m room with randomly placed people (seeded by the run's
# seed) crossing it, density in people per square metre (0.05: 2 people, 0.3: 14,
# 0.6: 29). People are ORCA agents. The robot crosses from (-3, 0) to (3, 0) and couples
# itself with its 3 nearest people at each step (max_humans); the others are predicted by
# their open-space prior. Cooperative people would make this far too slow.
#
#   ergodic-dso sweep experiments/crowd_density.yaml --out results/experiments/crowd_density
name: crowd_density
description: open room crowd density x strategies (ORCA crowd, 3 nearest people coupled)
run: ergodic_dso.experiments:run_episode
base:
  scene: open_room
  human: orca
  max_time: 10.0       # long enough for the robot to cross the room (6 m)
  horizon: 8
  n_particles: 64
  max_humans: 3
  scene_kwargs:
    width: 8.0
    height: 6.0
grid:
  scene_kwargs.density: [0.05, 0.3, 0.6]
  strategy: [dsc-particle, dsc-gaussian, tsc, ptp]
seeds: [0, 1]
