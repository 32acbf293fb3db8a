# The full recorded-pedestrian protocol on eth: the robot in place of every eligible person
# (tracks of at least 4 s and 2 m; 326 of them), everyone else replayed as recorded, the
# predictions from the past only (ergodic_dso.studies.recorded_protocol). "seed" is the rank
# of the replaced person among the eligible tracks. DistNav's outcomes per episode (collision
# below 0.21 m, discomfort 0.21 to 0.3 m, a path more than 1.25 times the person's) beside
# the person's own.
#
#   ergodic-dso sweep experiments/pedestrians_eth.yaml --out results/pedestrians_full/eth
#
# The sequence path is relative to the directory the command runs in (the repository root).
name: pedestrians_eth
description: every eligible track of eth replaced by the robot, four strategies
run: recorded
base:
  sequence: ../shared/data/pedestrians/eth
  horizon: 12
  n_particles: 128
grid:
  strategy: [ptp, tsc, dsc-gaussian, dsc-particle]
seeds: {range: [0, 326]}
order: seeds    # every strategy on a person before the next person: a run cut short is unbiased
