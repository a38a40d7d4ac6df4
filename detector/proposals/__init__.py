"""2D proposals: the container and its merge (re-exported here), the RGB proposal
network (:mod:`detector.proposals.proposal_net`) and the LiDAR clusters
(:mod:`detector.proposals.lidar`)."""

from detector.proposals.proposal_set import (
    SOURCE_BOTH,
    SOURCE_LIDAR,
    SOURCE_ORACLE,
    SOURCE_RGB,
    Proposals,
    merge_proposals,
    oracle_proposals,
)

__all__ = [
    "SOURCE_BOTH",
    "SOURCE_LIDAR",
    "SOURCE_ORACLE",
    "SOURCE_RGB",
    "Proposals",
    "merge_proposals",
    "oracle_proposals",
]
