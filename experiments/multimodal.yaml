# Multimodal human priors: "door A or door B".
#
# A two-door room (doors 1.2 m wide at y = -1.5 and +1.5 in a wall at x = 0). The robot
# walks through the lower door; the person starts between the doors on the other side and
# really takes the lower one too (true_mode 0: a conflict in the robot's door). The robot
# predicts the person with a two-mode mixture (one mode through each door) whose weight on
# the true door varies. dsc-particle samples the mixture; dsc-gaussian, tsc and ptp use its
# moment-matched Gaussian (mean between the doors, a wide lateral spread). The person is an
# ORCA agent (cheap and reactive); seeds jitter its start (start_noise) and the particles.
#
#   ergodic-dso sweep experiments/multimodal.yaml --out results/experiments/multimodal
name: multimodal
description: two-door room, mixture prior weights x strategies (ORCA human through the robot's door)
run: ergodic_dso.experiments:run_episode
base:
  scene: two_door_room
  human: orca
  max_time: 12.0       # long enough for the robot to reach its goal through a door
  horizon: 10
  n_particles: 64
  start_noise: 0.15
  scene_kwargs:
    robot_start: [-3.0, -1.5]
    robot_goal: [3.0, -1.5]
    human_start: [3.0, 0.0]
    human_goal: [-3.0, 0.0]
  prior:
    kind: mixture
    via: doors          # one mode through each door centre: doors[0] lower, doors[1] upper
    true_mode: 0        # the person really takes the lower door (the robot's)
grid:
  # [weight of the lower (true) door, weight of the upper door]
  prior.weights: [[0.2, 0.8], [0.5, 0.5], [0.8, 0.2]]
  strategy: [dsc-particle, dsc-gaussian, tsc, ptp]
seeds: [0, 1]
