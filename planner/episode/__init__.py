"""The episode: the sense–map–plan–execute loop (:mod:`.loop`) and the figure snapshot
(:mod:`.snapshot`)."""

from anatomap.planner.episode.loop import (
    Episode,
    EpisodeCancelled,
    EpisodeResult,
    IterationRecord,
    IterationView,
    open_episode,
    run_episode,
    start_vertex_for,
)

__all__ = [
    "Episode",
    "EpisodeCancelled",
    "EpisodeResult",
    "IterationRecord",
    "IterationView",
    "open_episode",
    "run_episode",
    "start_vertex_for",
]
