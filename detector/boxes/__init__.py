"""Box geometry in KITTI's frames, exact IoU, non-maximum suppression and matching.

Pure numpy; frames and the corner order are those of ``docs/design.md`` §1.
"""
