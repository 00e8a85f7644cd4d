# Scale test: eight robot processes and the world server on one machine, a 100 x 100 grid,
# lockstep. Four robots are scout-and-task, four task-only; sensors as in the paper files.
# `miucb up deploy/teams/scale-eight-100.yaml` runs it (see docs/results.md, "Scale").
name: scale-eight-100
description: eight robots (four scouts) on a 100 m x 100 m grid
map:
  size: [100, 100]
  cell: 1.0
  obstacles:
  - [85, 58, 92, 66]
  - [54, 70, 62, 74]
  - [9, 30, 13, 38]
  - [82, 5, 87, 12]
  - [16, 72, 19, 77]
  - [74, 30, 79, 34]
  - [66, 26, 74, 31]
  - [45, 47, 51, 53]
  - [48, 89, 55, 96]
  - [64, 57, 69, 65]
  - [44, 23, 52, 26]
  - [77, 57, 80, 60]
  - [42, 8, 45, 14]
  - [87, 44, 94, 52]
  - [74, 58, 79, 64]
  - [27, 47, 32, 51]
  - [89, 6, 92, 10]
  - [87, 63, 95, 67]
targets: {count: 10}
prior: 0.01
sensors:
  longrange:
    kind: scout
    range: 12.0
    visibility:
    - [0.0, 0.9]
    - [12.0, 0.3]
    line_of_sight: true
    p_detect: 0.9
    p_false: 0.03
  camera: {kind: task, radius: 2.0, p_visible: 1.0, line_of_sight: true}
robots:
- id: r1
  roles: [scout, task]
  start: [6.0, 2.0]
  step: 2.5
- id: r2
  roles: [task]
  start: [18.0, 2.0]
  step: 2.5
- id: r3
  roles: [scout, task]
  start: [30.0, 2.0]
  step: 2.5
- id: r4
  roles: [task]
  start: [42.0, 2.0]
  step: 2.5
- id: r5
  roles: [scout, task]
  start: [54.0, 2.0]
  step: 2.5
- id: r6
  roles: [task]
  start: [66.0, 2.0]
  step: 2.5
- id: r7
  roles: [scout, task]
  start: [78.0, 2.0]
  step: 2.5
- id: r8
  roles: [task]
  start: [90.0, 2.0]
  step: 2.5
mission: {steps: 30, objective: mi_ucb, delta: 0.5, headings: 8, task_reports_empty: true}
planner: {horizon: 8, iterations: 500, rounds: 2}
