"""Episodes: R2R-CE-format episode and ground-truth files, in the project's world frame.

Habitat-frame data is converted only in `vln_policy.episodes.habitat_frame`.
"""

from vln_policy.episodes.r2r import (
    ACTIONS,
    MAX_INSTRUCTION_WORDS,
    Episode,
    EpisodeFileError,
    EpisodeFileNotFoundError,
    EpisodeSet,
    Goal,
    GroundTruth,
    GroundTruthSet,
    read_episodes,
    read_ground_truth,
    write_episodes,
    write_ground_truth,
)
from vln_policy.episodes.swap import (
    InstructionSwap,
    SwapConfig,
    path_key,
    swap_instructions,
    swapped_episode,
)

__all__ = [
    "ACTIONS",
    "MAX_INSTRUCTION_WORDS",
    "Episode",
    "EpisodeFileError",
    "EpisodeFileNotFoundError",
    "EpisodeSet",
    "Goal",
    "GroundTruth",
    "GroundTruthSet",
    "InstructionSwap",
    "SwapConfig",
    "path_key",
    "read_episodes",
    "read_ground_truth",
    "swap_instructions",
    "swapped_episode",
    "write_episodes",
    "write_ground_truth",
]
