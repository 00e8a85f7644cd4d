# The paper's second experiment (Lee et al., section VI-A, fig. 4): four robots, all task robots,
# one to four of them also scouts (this file has two; `miucb experiment paper-composition` varies
# it); at most 30 steps (the mission ends once every target is confirmed, which the paper's
# fixed number of steps does not); five random targets. Metric: reward per unit distance.
# Grid, sensors, delta and planner budget are ours (the paper gives none); they match the
# two-robot file so the two experiments differ only in the team.
name: paper-composition
description: four task robots, two of them also scouts, five targets

map:
  size: [25, 25]          # 50 m x 50 m at 2 m per cell, as chosen for the two-robot file
  cell: 2.0
  obstacles:
    - [7, 5, 9, 12]
    - [14, 14, 20, 16]
    - [3, 17, 6, 21]
    - [17, 4, 19, 8]

targets:
  count: 5

prior: 0.01

sensors:
  longrange:
    kind: scout
    range: 12.0
    visibility: [[0.0, 0.9], [12.0, 0.3]]
    line_of_sight: true
    p_detect: 0.9
    p_false: 0.03
  camera:
    kind: task
    radius: 2.0
    p_visible: 1.0
    line_of_sight: true

robots:
  - {id: r1, roles: [scout, task], start: [4.0, 4.0], step: 2.5}
  - {id: r2, roles: [scout, task], start: [46.0, 4.0], step: 2.5}
  - {id: r3, roles: [task], start: [4.0, 46.0], step: 2.5}
  - {id: r4, roles: [task], start: [46.0, 46.0], step: 2.5}

mission:
  steps: 30
  objective: mi_ucb
  delta: 1.0
  headings: 8
  task_reports_empty: false

planner:
  horizon: 8
  iterations: 1000        # rollouts per robot per step, as for the two-robot file
  rounds: 4
  rollouts_per_update: 10
  updates_per_resample: 2
  top_n: 10
  gamma: 0.99
  c_p: 0.36
