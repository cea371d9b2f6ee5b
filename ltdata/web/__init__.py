"""Local web apps (the robot console, `ltdata annotate` and `ltdata view`): one loopback server
and one security rule for all of them (ltdata/web/security.py, ltdata/web/server.py)."""

from .._lazy import lazy_exports

_EXPORTS = {"LocalServer": ".server", "bind_loopback": ".server", "WebGuard": ".security",
            "GuardMiddleware": ".security", "BadRequest": ".security", "json_object": ".security"}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
