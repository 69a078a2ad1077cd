"""Datasets: one Episode interface, readers/writers for LeRobot v3 and robomimic-style HDF5, statistics,
training samples, augmentation and caches."""
from .episode import Episode, EpisodeSource, iter_episodes

__all__ = ["Episode", "EpisodeSource", "iter_episodes"]
