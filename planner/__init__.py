"""DA-RHP planning core: pure numerics, no I/O, no clock, no global RNG.

World frame is ROS ENU (x east, y north, z up), metres, radians.
"""
