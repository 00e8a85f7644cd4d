"""The benchmarks of `miucb bench`: planner speed and memory against baselines measured in the same
run (speed.py), plan quality at stored probe states (quality.py, probes.py, scenarios.py), and
teams of robot processes (scale.py). They print figures; nothing here is asserted by a test."""
