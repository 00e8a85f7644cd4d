# The paper's second practical demonstration (Lee et al., section VI-B: four drones over RAAF
# Base Point Cook, buildings modelled from a satellite image, alleyways and corners that limit
# visibility, confirmations that are not reported), in its spirit: a 60 m x 60 m air base drawn
# by deploy/teams/maps/make_maps.py as a ROS map_server map (a PNG, 0.5 m a pixel, resampled
# here to 2 m cells: 30 x 30). An apron along the south; three rows of hangars with alleyways
# of 4 m between them, not in line from row to row; a workshop east of the rows with a strip
# of 4 m behind it; a shed and a control tower on the grass. Every sensor needs line of sight,
# so an alley is seen only from straight down it. Two scout-and-task drones (red, orange) and
# two task-only drones (green, cyan) start on the apron.
# Four targets, given, so that the scripted failures can name them: one in the first alley of
# the first row (6, 7), one at the foot of the strip behind the workshop (28, 7), one in an
# alley of the middle row (9, 15) and one in an alley of the last row (12, 22).
# The paper's perception failures, scripted: two confirmations never reported, by two different
# drones. Red's looks at (6, 7) up to step 12 are lost, and so is anyone's look at (28, 7) up
# to step 18 (red works the west; the drone that comes to the strip is orange or, cued by it,
# cyan). The drone does not know: the target stays open, and the team must see it again (a
# teammate, or the same drone after the window). `miucb simulate demo-airbase` lists the lost
# looks and who confirmed each target in the end. A lost look is neither a hit nor an empty look.
# Settings tuned on seeds 1-10, tuning seeds only: the map, targets, starts and failures first;
# then (issue 26) task cameras' empty looks fused as evidence (task_reports_empty: true, so no
# task-only drone circles a cell it has checked), chosen by a rule written down first over the
# same with delta 0.5 and with 80 steps (80 steps: the same missions on all ten): 10 of 10 tuning
# seeds confirm every target, 4.4% of robot-steps dithering (72 of 1,640). Results are on
# evaluation seeds 10000-10009; docs/environments.md gives them and every candidate's figures.
name: demo-airbase
description: four drones over an air base's rows of hangars, two confirmations never reported

map:
  image: maps/demo-airbase.yaml   # map_server YAML + PNG, relative to this file
  cell: 2.0                       # 4 x 4 pixels a cell: 30 x 30 cells

targets:
  cells: [[6, 7], [28, 7], [9, 15], [12, 22]]   # [column, row] of 2 m cells from the south-west

prior: 0.01

sensors:
  longrange:
    kind: scout
    range: 12.0
    visibility: [[0.0, 0.9], [12.0, 0.3]]
    line_of_sight: true   # the hangars hide the alleys
    p_detect: 0.9
    p_false: 0.03
  camera:
    kind: task
    radius: 2.0
    p_visible: 1.0
    line_of_sight: true

robots:
  - {id: red, roles: [scout, task], start: [5.0, 5.0], step: 2.5}
  - {id: orange, roles: [scout, task], start: [57.0, 5.0], step: 2.5}
  - {id: green, roles: [task], start: [25.0, 5.0], step: 2.5}
  - {id: cyan, roles: [task], start: [45.0, 5.0], step: 2.5}

mission:
  steps: 70
  objective: mi_ucb
  delta: 1.0
  headings: 8
  task_reports_empty: true   # a task look that finds nothing is evidence (issue 26)

planner:
  horizon: 8
  iterations: 400
  rounds: 4
  gamma: 0.99
  c_p: 0.36

perception:
  unreported:
    events:               # scripted losses: every given field must match
      - {robot: red, cell: [6, 7], to_step: 12}
      - {cell: [28, 7], to_step: 18}
