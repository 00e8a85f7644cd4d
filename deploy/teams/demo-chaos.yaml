# Scripted chaos (`miucb up deploy/teams/demo-chaos.yaml`): the paper's two-robot team (see
# paper-two-robots.yaml) while the launcher kills, restarts and pauses its processes at given
# mission steps. Each service's `chaos` list is played by `miucb up` only (the other commands
# ignore it); an event fires once the world has reported its `at_step` done (DIR/events.jsonl):
#   {at_step: N, action: kill}               SIGKILL the service's process group
#   {at_step: M, action: start}              start a killed robot again, with --rejoin (M > N)
#   {at_step: N, action: pause, seconds: T}  SIGSTOP, then SIGCONT T seconds later
# A chaos kill is not a failure: it counts neither towards the exit status nor the restart
# limit, and `restart: on-failure` does not restart the robot before its scripted start. The
# world has no `start` (no step ends without it): a killed world comes back through its own
# `restart: on-failure`, with --resume from its ledger.
name: demo-chaos
description: the paper's two-robot team with scripted process faults (kill, restart, pause)

map:
  size: [20, 20]          # cells; 40 m x 40 m at 2 m per cell
  cell: 2.0
  obstacles:
    - [6, 4, 8, 10]
    - [12, 11, 17, 13]
    - [3, 14, 6, 17]

targets:
  count: 3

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
  steps: 60               # long enough for every fault to land mid-mission
  objective: mi_ucb
  delta: 1.0
  headings: 8
  task_reports_empty: false

planner:                  # more rollouts per step than the paper's file: slower steps (about
  horizon: 8              # 0.1 s each on two cores), so that a process restart (about 1 s)
  iterations: 1500        # costs a few steps, not the rest of the mission
  rounds: 2
  rollouts_per_update: 10
  updates_per_resample: 2
  top_n: 10
  gamma: 0.99
  c_p: 0.36

runtime:
  lease_ms: 1000          # a paused process is given up on after about 1 s (the pause is 3 s)

services:
  green:
    restart: on-failure   # applies to real crashes only, never to the scripted kill below
    chaos:
      - {at_step: 5, action: kill}     # SIGKILL: red and the world see its token vanish
      - {at_step: 9, action: start}    # back with --rejoin: belief from red, pose from the world
  red:
    chaos:
      - {at_step: 18, action: pause, seconds: 3}   # longer than the lease: green sees it go
  world:                  #                          and come back
    restart: on-failure   # so that the killed world comes back, resuming from its ledger
    chaos:
      - {at_step: 25, action: kill}
