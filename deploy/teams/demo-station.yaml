# The paper's first practical demonstration (Lee et al., section VI-B: four drones over an urban
# area near Roma St. Station, Brisbane, with open and cluttered terrain, a tall building and a
# parking lot), in its spirit: a 60 m x 60 m block drawn by deploy/teams/maps/make_maps.py as a
# ROS map_server map (0.5 m a pixel, resampled here to 2 m cells: 30 x 30). From south to north:
# the rail corridor (six rails, two platform canopies, the station building), a street, open
# ground in the west, a low block, the tall building in the east and a parking lot in the upper
# middle whose parked cars (three rows of bays, 60% taken) are small obstacles that break the
# scouts' line of sight. Two scout-and-task drones (red, orange) and two task-only drones
# (green, cyan) start along the street; four targets placed by the seed.
# Sensors, delta and the planner's settings are the paper team files'; 400 rollouts per robot
# per step keep a mission under a minute on two cores. Settings tuned on seeds 1-10, tuning seeds
# only: four targets and 60 steps first; then (issue 26) task cameras' empty looks fused as
# evidence (task_reports_empty: true, so no task-only drone circles a cell it has checked),
# chosen by a rule written down first over the same with delta 0.5 and with 70 steps: 10 of 10
# tuning seeds confirm every target, 1.5% of robot-steps dithering (24 of 1,584). Results are on
# evaluation seeds 10000-10009; docs/environments.md gives them and every candidate's figures.
name: demo-station
description: four drones over an urban block by a railway station (map from a map_server image)

map:
  image: maps/demo-station.yaml   # map_server YAML + PGM, relative to this file
  cell: 2.0                       # 4 x 4 pixels a cell: 30 x 30 cells

targets:
  count: 4                # placed by the seed on free cells away from the starts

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
  - {id: red, roles: [scout, task], start: [5.0, 19.0], step: 2.5}
  - {id: orange, roles: [scout, task], start: [55.0, 19.0], step: 2.5}
  - {id: green, roles: [task], start: [25.0, 21.0], step: 2.5}
  - {id: cyan, roles: [task], start: [37.0, 21.0], step: 2.5}

mission:
  steps: 60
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
