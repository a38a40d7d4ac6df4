"""The simulated world: highway-env traffic, its pybullet mirror, the cars' shape, ground truth."""
