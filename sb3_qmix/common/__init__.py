"""Shared building blocks: the episode replay buffer and the expert-exploration callback."""

from sb3_qmix.common.buffers import EpisodeBatch, EpisodeReplayBuffer
from sb3_qmix.common.callbacks import ExpertExplorationCallback

__all__ = ["EpisodeBatch", "EpisodeReplayBuffer", "ExpertExplorationCallback"]
