"""Raw collect episodes: discovery and manifests, robot logs and frame-time tables, video probing,
the guards every untrusted path and table goes through, and writers of the raw layout."""

from .._lazy import lazy_exports

_EXPORTS = {
    "RawEpisode": ".raw", "CameraSpec": ".raw", "discover_episodes": ".raw", "read_manifest": ".raw",
    "screen_episodes": ".raw", "RawEpisodeWriter": ".raw",
    "RobotLog": ".robot_log", "load_robot_log": ".robot_log",
    "VideoInfo": ".video", "probe_video": ".video",
    "SyntheticSpec": ".synthetic", "write_synthetic_episode": ".synthetic", "generate_corpus": ".synthetic",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
