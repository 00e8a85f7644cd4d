# The paper's second experiment (Lee et al., section VI-A, fig. 4) set up as the paper describes
# it, as paper-two-robots-faithful.yaml does for the first: four task robots, the first k of them
# also scouts (this file has two; `miucb experiment paper-composition-faithful` varies k from 1
# to 4); five targets at random; a uniform prior; 2.5 m per step. What differs from
# paper-composition.yaml, and why (docs/results.md, "The faithful composition", lists every
# setting tried on tuning seeds):
# - a fixed mission length: the mission does not end when every target is confirmed, so reward
#   per distance counts confirmations and distance over the same steps for every method;
# - the step count at which expectimax's mean fraction on the tuning seeds (two scouts) is
#   nearest 2/3, not at the ceiling where most runs confirm everything;
# - a task robot plans far enough to reach any cue: horizon 12 x 2.5 m + 2 m = 32 m on a 30 m
#   map (paper-composition: 22 m on a 50 m map), all four starting in one corner;
# - task cameras' looks are evidence: a look that finds nothing is fused (Bayes with P(visible)
#   = 1: the cell is empty), for the robot and its team, so no robot circles a checked cell.
name: paper-composition-faithful
description: paper fig. 4 as described; fixed length, a task reach covering the map, task looks as evidence

map:
  size: [15, 15]          # cells; 30 m x 30 m at 2 m per cell, as paper-two-robots-faithful.yaml
  cell: 2.0
  obstacles:              # paper-two-robots-faithful.yaml's three buildings
    - [4, 3, 6, 8]
    - [9, 8, 13, 10]
    - [2, 10, 4, 13]

targets:
  count: 5                # placed by the seed on free cells away from the starts

prior: 0.05               # uniform P(target) per free cell; chosen on tuning seeds over 0.025 (5 targets
                          # expected on the 201 free cells): docs/results.md, "The faithful composition"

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

robots:                   # side by side in one corner, as in paper-two-robots-faithful.yaml, so the
                          # two faithful experiments differ only in the team
  - {id: r1, roles: [scout, task], start: [3.0, 3.0], step: 2.5}
  - {id: r2, roles: [scout, task], start: [5.5, 3.0], step: 2.5}
  - {id: r3, roles: [task], start: [3.0, 5.5], step: 2.5}
  - {id: r4, roles: [task], start: [5.5, 5.5], step: 2.5}

mission:
  steps: 10               # expectimax's mean fraction on tuning seeds is 0.633 here (median 0.6)
  objective: mi_ucb
  delta: 1.0
  headings: 8
  task_reports_empty: true        # task looks are evidence
  end_when_all_confirmed: false   # a fixed length

planner:
  horizon: 12             # 30 m ahead: a task robot reaches across the map
  iterations: 1000
  rounds: 4
  rollouts_per_update: 10
  updates_per_resample: 2
  top_n: 10
  gamma: 0.99
  c_p: 0.36
