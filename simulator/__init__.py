"""fdir.simulator: the space segment (orbit, environment, dynamics, sensors, actuators) and the
on-board flight software (EKF, attitude control, momentum dumping) of the thesis CubeSat.

It imports numpy, sgp4, ppigrf and numba only; it knows nothing of the ground segment.
"""
