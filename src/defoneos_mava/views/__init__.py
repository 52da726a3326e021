"""Operator views: what a person looks at after (or during) an episode. Every view reads one
``Track`` (an episode as host arrays: positions, attitudes, events, zones, the geodetic origin)
and knows nothing of JAX; ``track.record_episode`` makes a Track from a simulated episode."""

from .track import DEFAULT_ORIGIN, Event, Track, TrackRecorder, Zone, record_episode

__all__ = ["DEFAULT_ORIGIN", "Event", "Track", "TrackRecorder", "Zone", "record_episode"]
