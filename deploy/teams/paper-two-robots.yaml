# The paper's first experiment (Lee et al., section VI-A, fig. 3): two robots, red is
# scout-and-task, green is task-only; three targets placed at random; uniform prior; 2.5 m per
# step; belief update and re-plan after every step. The paper gives no grid, sensor ranges,
# confusion matrix, delta or planner budget: the values below are ours, chosen so that one robot
# cannot sweep the map in the mission time (so scouting matters) and a scout reading is evidence
# but not proof (so task robots must come close).
name: paper-two-robots
description: one scout-and-task robot (red) and one task-only robot (green), three targets

# Chosen on tuning seeds 1000-1031 (never reported; docs/results.md lists what was tried):
# 2 m cells, delta 1, task sensors that report confirmations only (as in the paper's belief
# model, where only scouts' measurements are fused), 40 steps.
map:
  size: [20, 20]          # cells; 40 m x 40 m at 2 m per cell
  cell: 2.0
  obstacles:              # known buildings, [x0, y0, x1, y1] in cells (half-open)
    - [6, 4, 8, 10]
    - [12, 11, 17, 13]
    - [3, 14, 6, 17]

targets:
  count: 3                # placed by the seed on free cells away from the starts

prior: 0.01               # uniform P(target) per free cell: ~3.6 targets expected, 3 placed

sensors:
  longrange:              # red's low-resolution, long-range sensor
    kind: scout
    range: 12.0           # metres
    visibility: [[0.0, 0.9], [12.0, 0.3]]   # P(sees a cell) falls linearly with distance
    line_of_sight: true
    p_detect: 0.9         # P(y=1 | target)
    p_false: 0.03         # P(y=1 | empty): with the prior, one hit -> 0.23, two -> 0.91
  camera:                 # short-range confirmation sensor
    kind: task
    radius: 2.0           # metres; a target within it (in line of sight) is confirmed
    p_visible: 1.0
    line_of_sight: true

robots:
  - id: red
    roles: [scout, task]
    start: [4.0, 4.0]
    step: 2.5
  - id: green
    roles: [task]
    start: [6.5, 4.0]
    step: 2.5

mission:
  steps: 40               # 100 m of travel per robot
  objective: mi_ucb       # or expectimax
  delta: 1.0              # weight of the CGF against the information term
  headings: 8
  task_reports_empty: false   # the paper fuses scouts' measurements only

planner:
  horizon: 8              # primitives per planned sequence (20 m ahead)
  iterations: 1000        # rollouts per robot per step (chosen on `miucb bench --quality`)
  rounds: 4               # plan exchanges per step
  rollouts_per_update: 10 # Best et al.: 10 rollouts per distribution update
  updates_per_resample: 2    # tau: X re-chosen every 20 rollouts (`miucb bench --quality`)
  top_n: 10               # |X|
  gamma: 0.99
  c_p: 0.36
