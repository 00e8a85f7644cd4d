# The paper's first experiment (Lee et al., section VI-A, fig. 3) set up as the paper describes
# it, where paper-two-robots.yaml keeps the settings chosen for the first planner: red is
# scout-and-task, green task-only; three targets at random; a uniform prior; 2.5 m per step.
# What differs from paper-two-robots.yaml, and why (docs/results.md, "The faithful
# configuration", lists every setting tried on tuning seeds):
# - a fixed mission length: the mission does not end when every target is confirmed, so
#   confirmations and distance are counted over the same steps for every method;
# - the step count at which expectimax's median fraction on the tuning seeds is 2/3, not at
#   the ceiling where both methods confirm everything;
# - a task robot plans far enough to reach any cue: horizon 12 x 2.5 m + 2 m = 32 m on a 30 m
#   map (paper-two-robots: 22 m on a 40 m map);
# - task cameras' looks are evidence: a look that finds nothing is fused (Bayes with P(visible)
#   = 1: the cell is empty), for the robot and its team, so no robot circles a checked cell.
name: paper-two-robots-faithful
description: paper fig. 3 as described; fixed length, a task reach covering the map, task looks as evidence

map:
  size: [15, 15]          # cells; 30 m x 30 m at 2 m per cell
  cell: 2.0
  obstacles:              # paper-two-robots.yaml's three buildings, scaled to the map
    - [4, 3, 6, 8]
    - [9, 8, 13, 10]
    - [2, 10, 4, 13]

targets:
  count: 3                # placed by the seed on free cells away from the starts

prior: 0.05               # uniform P(target) per free cell; chosen on tuning seeds over 0.015 (3 targets
                          # expected on the 201 free cells): docs/results.md, "The faithful configuration"

sensors:
  longrange:              # red's low-resolution, long-range sensor
    kind: scout
    range: 12.0           # metres
    visibility: [[0.0, 0.9], [12.0, 0.3]]   # P(sees a cell) falls linearly with distance
    line_of_sight: true
    p_detect: 0.9         # P(y=1 | target)
    p_false: 0.03         # P(y=1 | empty)
  camera:                 # short-range confirmation sensor
    kind: task
    radius: 2.0           # metres; a target within it (in line of sight) is confirmed
    p_visible: 1.0
    line_of_sight: true

robots:
  - id: red
    roles: [scout, task]
    start: [3.0, 3.0]
    step: 2.5
  - id: green
    roles: [task]
    start: [5.5, 3.0]
    step: 2.5

mission:
  steps: 16               # expectimax's median fraction on tuning seeds is 2/3 here (mean 0.667)
  objective: mi_ucb       # or expectimax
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
