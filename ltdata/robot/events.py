"""The session's event log: what happened, to which robot, when; shown by the consoles, kept as JSON Lines."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .timebase import now_ns, to_host_ns


@dataclass(frozen=True)
class Event:
    time_ns: int
    robot: str  # "" = the session
    kind: str  # info | instruction | slow_step | stale_camera | watchdog | clamp | fault | stop | error ...
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"host_time_ns": to_host_ns(self.time_ns), "robot": self.robot, "kind": self.kind,
                "message": self.message}


class EventLog:
    """Thread-safe event list with listeners (the consoles) and an optional JSON Lines file."""

    def __init__(self, path: Path | None = None):
        self._lock = threading.Lock()
        self.events: list[Event] = []
        self._listeners: list[Callable[[Event], None]] = []
        self._file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(path, "a", buffering=1)

    def listen(self, fn: Callable[[Event], None]) -> None:
        self._listeners.append(fn)

    def add(self, robot: str, kind: str, message: str) -> Event:
        event = Event(now_ns(), robot, kind, message)
        with self._lock:
            self.events.append(event)
            if self._file is not None:
                self._file.write(json.dumps(event.to_dict()) + "\n")
        for fn in list(self._listeners):
            fn(event)
        return event

    def of(self, kind: str, robot: str | None = None) -> list[Event]:
        with self._lock:
            return [e for e in self.events if e.kind == kind and (robot is None or e.robot == robot)]

    def recent(self, n: int) -> list[Event]:
        with self._lock:
            return self.events[-n:]

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
