"""What starts and supervises a mission's processes: `miucb up` (up.py), the launch plan (plan.py:
which processes, with which arguments and environment), the supervisor (supervisor.py: restarts,
scripted chaos, clean shutdown) and the `miucb world` / `miucb agent` process commands
(commands.py). It announces a running mission in deploy/running.py's registry, which the
watching tools read."""
