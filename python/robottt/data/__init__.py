"""Episodes in memory: the one in-memory form shared by the sim, the episode log and the trainer."""

from robottt.data.episode import SOURCES, Episode

__all__ = ["Episode", "SOURCES"]
