"""The ego's sensors: the rig, the camera, the LiDAR and their degradation."""
