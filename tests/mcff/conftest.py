"""Fixtures of the command-line tests."""

from __future__ import annotations

import pytest

from detector.io import kitti as kitti_io


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Three sandbox frames, listed in every split (module scope: a module may rewrite them)."""
    from mcff_gym.sandbox import SandboxConfig, generate

    root = tmp_path_factory.mktemp("sandbox") / "data"
    generate(root, SandboxConfig(frames=3, seed=7, frames_per_episode=3), progress=False)
    ids = sorted(p.stem for p in (root / "training" / "label_2").glob("*.txt"))
    for split in kitti_io.SPLITS:
        kitti_io.write_split(root, split, ids)
    return root
