# CrowdNav circle crossing with the robot VISIBLE to the 5 ORCA people (they avoid it as one
# of their own, taking half of every avoidance): the setting where coupled prediction and
# planning could pay, since here people do make room. Every policy on the protocol's 500
# cases (case i generated with seed 100 + i, as in crowdnav_circle.yaml); the library's
# strategies with the per-step planner (PlannerConfig(motion=False), no passing-side
# search; the motion planner is too slow for hundreds of episodes on this machine), each
# predicting every person at constant velocity.
#
#   nice -n 10 ergodic-dso sweep experiments/crowdnav_visible.yaml --out results/crowdnav_visible --workers 1
#   python -m ergodic_dso.studies.crowdnav results/crowdnav_visible --by label
name: crowdnav_visible
description: CrowdNav circle crossing, 5 ORCA people who see the robot, every policy on 500 cases
run: crowdnav
base:
  scenario: circle
  n_humans: 5
  human: orca
  robot_visible: true
  horizon: 8
  n_particles: 64
runs:
  - {policy: orca, label: orca}
  - {policy: social-force, label: social-force}
  - {policy: ptp, label: cv-ptp, planner: {motion: false, passing_sides: false}}
  - {policy: tsc, label: tsc, planner: {motion: false, passing_sides: false}}
  - {policy: dsc-gaussian, label: dsc-gaussian, planner: {motion: false, passing_sides: false}}
  - {policy: dsc-particle, label: dsc-particle, planner: {motion: false, passing_sides: false}}
  - {policy: ibr, label: ibr, planner: {motion: false, passing_sides: false}}
seeds: {range: [0, 500]}
