"""MCFF-Gym: uncertainty-aware driving with a conformal camera-LiDAR fusion detector.

Importing the package is light: it loads neither pybullet nor torch. The
environments (issue 5) will be registered here by string entry point.
"""

__version__ = "0.1.0"
