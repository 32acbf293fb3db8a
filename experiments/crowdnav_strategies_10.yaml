# The library's strategies in a crowded CrowdNav setting: circle crossing with 10 invisible
# ORCA people (the ORCA and social-force robots' 500-case rows are in crowdnav_settings.yaml;
# 20 people: crowdnav_strategies_20.yaml).
# The strategies use the per-step planner (PlannerConfig(motion=False), no passing-side
# search) and predict every person at constant velocity, as in crowdnav_circle_strategies.yaml.
# Every policy runs on a case before the next case starts (order: seeds), so a run cut short
# covers the first cases of every policy alike.
#
#   ergodic-dso sweep experiments/crowdnav_strategies_10.yaml --out results/crowdnav_strategies_10 --workers 2
#   python -m ergodic_dso.studies.crowdnav results/crowdnav_strategies_10 --by label
name: crowdnav_strategies_10
description: CrowdNav circle crossing with 10 invisible ORCA people, library strategies (per-step planner) on 500 cases
run: crowdnav
base:
  scenario: circle
  human: orca
  robot_visible: false
  horizon: 8
  n_particles: 64
runs:
  - {n_humans: 10, policy: ptp, label: circle-10-orca-invisible/cv-ptp, planner: {motion: false, passing_sides: false}}
  - {n_humans: 10, policy: tsc, label: circle-10-orca-invisible/tsc, planner: {motion: false, passing_sides: false}}
  - {n_humans: 10, policy: dsc-gaussian, label: circle-10-orca-invisible/dsc-gaussian, planner: {motion: false, passing_sides: false}}
  - {n_humans: 10, policy: dsc-particle, label: circle-10-orca-invisible/dsc-particle, planner: {motion: false, passing_sides: false}}
  - {n_humans: 10, policy: ibr, label: circle-10-orca-invisible/ibr, planner: {motion: false, passing_sides: false}}
seeds: {range: [0, 500]}
order: seeds
