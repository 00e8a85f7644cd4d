# The paper's practical demonstrations (Lee et al., section VI): perception and sensor failures,
# and the team still confirms every target. The paper-two-robots team (red scout-and-task, green
# task-only) on a map of buildings, with all three failures at once:
#   1. obstacles unknown at the start (map.obstacles_known: false): the robots plan on an empty
#      map; the world still enforces the buildings (a move into one is refused and the robot
#      holds). What a robot's sensors see of a building (within reach, in line of sight), and
#      the cell a refused move ran into, goes into its reading and every teammate's map.
#   2. confirmations not reported to the team: red's looks at the target in cell (1, 5) are
#      always lost (scripted), and any look at an open target is lost with probability 0.25.
#      The robot itself does not know: the target stays open, and a teammate (or the same robot,
#      later) confirms it.
#   3. red's scout sensor goes blind for steps 3-12: it returns nothing then (its task sensor
#      still works).
# `miucb simulate demo-perception --seed 2` lists the lost confirmations and the obstacles found
# (seed 1 loses none on today's planner: docs/faults-and-chaos.md, "Perception failures").
name: demo-perception
description: paper-two-robots team, unknown buildings, lost confirmations, a blind scout

map:
  size: [20, 20]          # 40 m x 40 m at 2 m per cell
  cell: 2.0
  obstacles_known: false  # discovered by sensing; the world still enforces them
  ascii: |                # '#' = building; top row = highest y
    ....................
    ....................
    ...###........##....
    ...###........##....
    ...###..............
    ..............####..
    .........##.........
    .........##.........
    .........##.........
    ####.....##.....###.
    .........##.........
    .........##.........
    ...............##...
    ......#####.....#...
    ......#####.........
    ....................
    ......#.............
    ......#.............
    ......#.....####....
    ....................

targets:
  cells: [[1, 5], [4, 11], [12, 17], [16, 4]]   # explicit, so the scripted failure names one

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
  - id: red
    roles: [scout, task]
    start: [4.0, 4.0]
    step: 2.5
  - id: green
    roles: [task]
    start: [6.5, 4.0]
    step: 2.5

mission:
  steps: 60
  objective: mi_ucb
  delta: 1.0
  headings: 8
  task_reports_empty: false

planner:
  horizon: 8
  iterations: 300
  rounds: 4
  gamma: 0.99
  c_p: 0.36

perception:
  unreported:
    probability: 0.25     # any task-sensor hit of an open target is lost with this probability
    events:               # scripted: red's looks at (1, 5) are never reported (from_step,
      - {robot: red, cell: [1, 5]}   # to_step: a window of steps; without robot or cell: any)
  blind:
    - {robot: red, from_step: 3, to_step: 12}
