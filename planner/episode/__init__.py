"""The episode: the sense–map–plan–execute loop (:mod:`.loop`) and the figure snapshot
(:mod:`.snapshot`)."""

from anatomap.planner.episode.loop import (
    Deviation,
    Episode,
    EpisodeCancelled,
    EpisodeResult,
    IterationRecord,
    IterationView,
    Segment,
    open_episode,
    run_episode,
    start_vertex_for,
)

__all__ = [
    "Deviation",
    "Episode",
    "EpisodeCancelled",
    "EpisodeResult",
    "IterationRecord",
    "IterationView",
    "Segment",
    "open_episode",
    "run_episode",
    "start_vertex_for",
]
