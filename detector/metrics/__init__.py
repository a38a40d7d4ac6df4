"""Metrics of a detector's output: KITTI AP, MAU and coverage (``docs/design.md`` §5)."""
