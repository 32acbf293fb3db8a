# CrowdNav protocol, circle crossing, 5 ORCA people who do not see the robot (CrowdNav's
# test setting): 500 seeded test cases (case i generated with seed 100 + i), the cheap
# policies. The people start on a 4 m circle (perturbed by up to 0.5 m per axis) and head
# for the opposite point; the robot crosses from (0, -4) to (0, 4); radii 0.3 m, 1 m/s,
# dt 0.25 s, 25 s limit. cv-ptp is the library's ptp fed constant-velocity predictions
# (the runner's default prediction), with the per-step planner.
#
#   nice -n 10 ergodic-dso sweep experiments/crowdnav_circle.yaml --out results/crowdnav_circle --workers 1
#   python -m ergodic_dso.studies.crowdnav results/crowdnav_circle --by label
name: crowdnav_circle
description: CrowdNav circle crossing, 5 ORCA people, invisible robot, cheap policies x 500 cases
run: crowdnav
base:
  scenario: circle
  n_humans: 5
  human: orca
  robot_visible: false
  horizon: 8
runs:
  - {policy: orca, label: orca}
  - {policy: social-force, label: social-force}
  - {policy: ptp, label: cv-ptp, planner: {motion: false, passing_sides: false}}
seeds: {range: [0, 500]}
