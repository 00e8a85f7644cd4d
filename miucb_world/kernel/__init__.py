"""The shared kernel: the models every process of a mission may know (scenario, geometry, the
sensing types) and the network every process speaks (wire messages, the bus, keys, signatures,
validation). It imports nothing of the ground truth, the agents or the launcher; only
`zenoh_bus` imports zenoh.
"""
