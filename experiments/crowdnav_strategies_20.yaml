# The library's strategies in the most crowded CrowdNav setting: circle crossing with 20
# invisible ORCA people, on CrowdNav++'s 6 sqrt(2) m circle with its 50 s limit (as in
# crowdnav_settings.yaml, where the ORCA and social-force robots' 500-case rows are). On
# 2026-12-24 the last 1648 of the 2500 runs took 55 min with two workers on the 2-core AMD
# EPYC (about 20 s per case of the five policies on one core); the whole sweep about 2 h.
# The strategies use the per-step planner (PlannerConfig(motion=False), no passing-side
# search) and predict every person at constant velocity, as in crowdnav_circle_strategies.yaml.
# Every policy runs on a case before the next case starts (order: seeds), so a run cut short
# covers the first cases of every policy alike.
#
#   ergodic-dso sweep experiments/crowdnav_strategies_20.yaml --out results/crowdnav_strategies_20 --workers 2
#   python -m ergodic_dso.studies.crowdnav results/crowdnav_strategies_20 --by label
name: crowdnav_strategies_20
description: CrowdNav circle crossing with 20 invisible ORCA people, library strategies (per-step planner) on 500 cases
run: crowdnav
base:
  scenario: circle
  human: orca
  robot_visible: false
  horizon: 8
  n_particles: 64
runs:
  - {n_humans: 20, policy: ptp, label: circle-20-orca-invisible/cv-ptp, planner: {motion: false, passing_sides: false}, setting: {circle_radius: 8.48528137423857, time_limit: 50.0}}
  - {n_humans: 20, policy: tsc, label: circle-20-orca-invisible/tsc, planner: {motion: false, passing_sides: false}, setting: {circle_radius: 8.48528137423857, time_limit: 50.0}}
  - {n_humans: 20, policy: dsc-gaussian, label: circle-20-orca-invisible/dsc-gaussian, planner: {motion: false, passing_sides: false}, setting: {circle_radius: 8.48528137423857, time_limit: 50.0}}
  - {n_humans: 20, policy: dsc-particle, label: circle-20-orca-invisible/dsc-particle, planner: {motion: false, passing_sides: false}, setting: {circle_radius: 8.48528137423857, time_limit: 50.0}}
  - {n_humans: 20, policy: ibr, label: circle-20-orca-invisible/ibr, planner: {motion: false, passing_sides: false}, setting: {circle_radius: 8.48528137423857, time_limit: 50.0}}
seeds: {range: [0, 500]}
order: seeds
