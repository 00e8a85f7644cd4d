"""The tools that attach to a running mission from outside it, as Zenoh clients, and never launch
one: find it and open a session (client.py), the loop monitor and record share (loop.py), the
monitor, the MCAP recorder and its Foxglove channels and live server, zenoh-cli's decoder, the
partition figure's digests, and `miucb fault` (fault.py), the one that puts (on the mission's
control key)."""
