"""Files: the KITTI object benchmark's folder layout and the detector checkpoint."""
