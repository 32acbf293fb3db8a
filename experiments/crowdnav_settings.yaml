# The other CrowdNav settings for the two reactive baselines (ORCA and social-force robots):
# the robot visible to the people, square crossing, social-force people, and 10 and 20
# people. 20 people do not fit on the 4 m circle with CrowdNav's spacing (42 starts and
# goals 0.8 m apart on 25 m of circle): they get CrowdNav++'s circle of 6 sqrt(2) m and its
# 50 s limit (the robot still crosses the circle, from (0, -8.49) to (0, 8.49)).
#
#   nice -n 10 ergodic-dso sweep experiments/crowdnav_settings.yaml --out results/crowdnav_settings --workers 1
#   python -m ergodic_dso.studies.crowdnav results/crowdnav_settings --by label,policy
name: crowdnav_settings
description: CrowdNav settings (visible, square, social-force people, 10 and 20 people) x ORCA / social-force robots
run: crowdnav
base:
  horizon: 8
runs:
  - {label: circle-5-orca-visible, scenario: circle, n_humans: 5, human: orca, robot_visible: true}
  - {label: square-5-orca-invisible, scenario: square, n_humans: 5, human: orca, robot_visible: false}
  - {label: circle-5-sf-invisible, scenario: circle, n_humans: 5, human: social-force, robot_visible: false}
  - {label: circle-10-orca-invisible, scenario: circle, n_humans: 10, human: orca, robot_visible: false}
  - {label: circle-20-orca-invisible, scenario: circle, n_humans: 20, human: orca, robot_visible: false,
     setting: {circle_radius: 8.48528137423857, time_limit: 50.0}}
grid:
  policy: [orca, social-force]
seeds: {range: [0, 500]}
