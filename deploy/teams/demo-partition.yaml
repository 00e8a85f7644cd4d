name: demo-partition
description: >-
  four robots on a small map, for partitions and range-limited links: split them with
  `miucb fault demo-partition set --partition r1,r2/r3,r4`, heal with `clear`, and watch the
  belief digests agree again (`python3 -m deploy.digests`, docs/faults-and-chaos.md)

map:
  size: [24, 24]
  cell: 1.0
  obstacles:            # walls round the far target: it is never confirmed, so the mission runs
    - [18, 18, 23, 20]  # all its steps
    - [18, 21, 23, 23]
    - [18, 20, 20, 21]
    - [21, 20, 23, 21]

targets:
  cells: [[8, 5], [4, 12], [15, 10], [12, 18], [20, 20]]

prior: 0.02

sensors:
  longrange:
    kind: scout
    range: 8.0
    visibility: [[0.0, 0.9], [8.0, 0.3]]
    line_of_sight: true
    p_detect: 0.9
    p_false: 0.03
  camera:
    kind: task
    radius: 2.0
    p_visible: 1.0
    line_of_sight: true

robots:
  - {id: r1, roles: [scout, task], start: [3.0, 3.0], step: 2.0}
  - {id: r2, roles: [task], start: [6.0, 3.0], step: 2.0}
  - {id: r3, roles: [scout, task], start: [17.0, 3.0], step: 2.0}
  - {id: r4, roles: [task], start: [14.0, 3.0], step: 2.0}

mission:
  steps: 40
  headings: 8

planner:
  horizon: 5
  iterations: 1000      # about a second a step on two cores: time for live fault commands
  rounds: 1
