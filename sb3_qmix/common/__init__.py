"""Shared building blocks: the episode replay buffer."""

from sb3_qmix.common.buffers import EpisodeBatch, EpisodeReplayBuffer

__all__ = ["EpisodeBatch", "EpisodeReplayBuffer"]
