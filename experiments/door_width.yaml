# Door width x human flexibility: the bottleneck case study with a cooperative person.
#
# The paper's bottleneck room with the agents started 5 m apart (x = -2.5 and 2.5) so that
# the interaction at the door falls inside a short episode. The person is cooperative: it
# solves the same Gaussian distribution space coupling with its own true open-space spread
# true_std (0.1: stiff, 0.5: flexible) while the robot always assumes prior_std = 0.3, so
# true_std != 0.3 is a pacing mismatch. Deterministic (one seed): no part of these runs is
# random.
#
#   ergodic-dso sweep experiments/door_width.yaml --out results/experiments/door_width
name: door_width
description: bottleneck door width x cooperative human's true flexibility x strategies
run: ergodic_dso.experiments:run_episode
base:
  scene: bottleneck
  human: cooperative
  max_time: 12.0       # long enough for both to reach their goals (2.5 m each way)
  horizon: 10
  n_particles: 64     # few samples, fast: dsc-particle then freezes at the door (experiments/README.md)
  scene_kwargs:
    robot_start: [-2.5, 0.0]
    robot_goal: [2.5, 0.0]
    human_start: [2.5, 0.0]
    human_goal: [-2.5, 0.0]
grid:
  scene_kwargs.door_width: [1.2, 1.8]
  human_kwargs.true_std: [0.1, 0.5]
  strategy: [dsc-particle, dsc-gaussian, tsc, ptp]
seeds: [0]
