# The library's strategies beside the reactive baselines on two more CrowdNav settings with 5
# invisible people: square crossing (ORCA people) and circle crossing with social-force
# people, on the protocol's 500 cases of each (case i generated with seed 100 + i, as in
# every CrowdNav config here). The strategies use the per-step planner (PlannerConfig(motion=False),
# no passing-side search) and predict every person at constant velocity, as in
# crowdnav_circle_strategies.yaml; the ORCA and social-force robots run on the same cases
# (their 500-case rows are in crowdnav_settings.yaml). Every policy runs on a case before
# the next case starts (order: seeds), so a run cut short covers the first cases of every
# policy alike.
#
#   ergodic-dso sweep experiments/crowdnav_strategies_settings.yaml --out results/crowdnav_strategies_settings --workers 2
#   python -m ergodic_dso.studies.crowdnav results/crowdnav_strategies_settings --by label
name: crowdnav_strategies_settings
description: CrowdNav square crossing (ORCA people) and circle crossing (social-force people), invisible robot, every policy on 500 cases
run: crowdnav
base:
  n_humans: 5
  robot_visible: false
  horizon: 8
  n_particles: 64
runs:
  - {scenario: square, human: orca, policy: orca, label: square-5-orca-invisible/orca}
  - {scenario: square, human: orca, policy: social-force, label: square-5-orca-invisible/social-force}
  - {scenario: square, human: orca, policy: ptp, label: square-5-orca-invisible/cv-ptp, planner: {motion: false, passing_sides: false}}
  - {scenario: square, human: orca, policy: tsc, label: square-5-orca-invisible/tsc, planner: {motion: false, passing_sides: false}}
  - {scenario: square, human: orca, policy: dsc-gaussian, label: square-5-orca-invisible/dsc-gaussian, planner: {motion: false, passing_sides: false}}
  - {scenario: square, human: orca, policy: dsc-particle, label: square-5-orca-invisible/dsc-particle, planner: {motion: false, passing_sides: false}}
  - {scenario: square, human: orca, policy: ibr, label: square-5-orca-invisible/ibr, planner: {motion: false, passing_sides: false}}
  - {scenario: circle, human: social-force, policy: orca, label: circle-5-sf-invisible/orca}
  - {scenario: circle, human: social-force, policy: social-force, label: circle-5-sf-invisible/social-force}
  - {scenario: circle, human: social-force, policy: ptp, label: circle-5-sf-invisible/cv-ptp, planner: {motion: false, passing_sides: false}}
  - {scenario: circle, human: social-force, policy: tsc, label: circle-5-sf-invisible/tsc, planner: {motion: false, passing_sides: false}}
  - {scenario: circle, human: social-force, policy: dsc-gaussian, label: circle-5-sf-invisible/dsc-gaussian, planner: {motion: false, passing_sides: false}}
  - {scenario: circle, human: social-force, policy: dsc-particle, label: circle-5-sf-invisible/dsc-particle, planner: {motion: false, passing_sides: false}}
  - {scenario: circle, human: social-force, policy: ibr, label: circle-5-sf-invisible/ibr, planner: {motion: false, passing_sides: false}}
seeds: {range: [0, 500]}
order: seeds
