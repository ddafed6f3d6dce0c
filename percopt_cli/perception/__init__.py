"""Perception: the map p_hat from camera images to positions.

Only this package imports torch, and only :mod:`.model`, :mod:`.train` and the network
estimator do (lazily), so the simulator and bounds run without loading it.
"""
