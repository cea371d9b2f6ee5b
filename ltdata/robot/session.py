"""One operator, several robots: a `Session` routes instructions and stop commands to one robot or all,
keeps the instruction timeline, and its e-stop always reaches every robot."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import LtdataError
from .events import EventLog
from .runner import MONITOR_PERIOD_S, RobotRunner
from .timebase import now_ns, to_host_ns

ESTOP_CONFIRM_S = 2.0  # an arm's SDK e-stop that has not returned by then is reported as failed


@dataclass(frozen=True)
class EStopReport:
    """What an e-stop reached: the robots whose SDK stop returned, and why the others failed."""

    stopped: tuple[str, ...]
    failed: dict[str, str]

    def message(self) -> str:
        done = f"EMERGENCY STOP: every robot latched; SDK stop confirmed for {', '.join(self.stopped) or 'none'}"
        if not self.failed:
            return done
        return done + "; FAILED for " + "; ".join(f"{n}: {why}" for n, why in self.failed.items()) + \
            " (use the hardware e-stop)"


@dataclass(frozen=True)
class TimelineEntry:
    """One operator instruction: when, to whom, what, from which console."""

    time_ns: int
    robots: tuple[str, ...]
    text: str
    source: str

    def to_dict(self) -> dict[str, Any]:
        return {"host_time_ns": to_host_ns(self.time_ns), "robots": list(self.robots), "text": self.text,
                "source": self.source}


class Session:
    """One operator, several robots: routes commands, keeps the event log and instruction timeline."""

    def __init__(self, robots: list[RobotRunner], events: EventLog, timeline_path: Path | None = None):
        names = [r.name for r in robots]
        if len(set(names)) != len(names):
            raise LtdataError(f"robot names must be unique, got {names}")
        self.robots = {r.name: r for r in robots}
        self.events = events
        self.timeline: list[TimelineEntry] = []
        self._timeline_file = open(timeline_path, "a", buffering=1) if timeline_path else None
        self._lock = threading.Lock()
        self.closed = threading.Event()

    def targets(self, robot: str | None) -> list[RobotRunner]:
        """The robots a command names: all for None/""/"all"/"*", else the one (an unknown name is an error)."""
        if robot in (None, "", "all", "*"):
            return list(self.robots.values())
        if robot not in self.robots:
            raise LtdataError(f"no robot named {robot!r}; robots: {', '.join(self.robots)}")
        return [self.robots[robot]]

    def instruct(self, text: str, robot: str | None = None, source: str = "api") -> TimelineEntry:
        text = " ".join(text.split())
        if not text:
            raise LtdataError("empty instruction")
        targets = self.targets(robot)
        for r in targets:
            r.set_instruction(text)
        entry = TimelineEntry(now_ns(), tuple(r.name for r in targets), text, source)
        with self._lock:
            self.timeline.append(entry)
            if self._timeline_file is not None:
                self._timeline_file.write(json.dumps(entry.to_dict()) + "\n")
        self.events.add(",".join(entry.robots), "instruction", text)
        return entry

    def stop(self, robot: str | None = None) -> None:
        for r in self.targets(robot):
            r.stop_motion()

    def resume(self, robot: str | None = None) -> list[str]:
        return [m for r in self.targets(robot) if (m := r.resume())]

    def emergency_stop(self, source: str = "api") -> EStopReport:
        """Every robot, whatever was asked: all are latched first (no executor sends another setpoint),
        then each arm's SDK e-stop runs on its own thread, so one that raises or hangs never keeps
        another moving. Failures are reported (and logged), never raised."""
        robots = list(self.robots.values())
        for r in robots:
            r.latch_estop(source)
        results: dict[str, str] = {}

        def stop(r: RobotRunner) -> None:
            results[r.name] = r.emergency_stop(source)

        threads = [threading.Thread(target=stop, args=(r,), name=f"estop-{r.name}", daemon=True) for r in robots]
        for t in threads:
            t.start()
        deadline = time.monotonic() + ESTOP_CONFIRM_S
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        failed = {}
        for r in robots:
            why = results.get(r.name)
            if why is None:
                why = f"the SDK e-stop did not return within {ESTOP_CONFIRM_S:g} s"
                self.events.add(r.name, "fault", f"EMERGENCY STOP UNCONFIRMED: {why}; use the hardware e-stop")
            if why:
                failed[r.name] = why
        return EStopReport(tuple(r.name for r in robots if r.name not in failed), failed)

    def clear(self, robot: str, confirmed: bool) -> str:
        return self.targets(robot)[0].clear(confirmed)

    def status(self) -> dict[str, Any]:
        return {"robots": [r.status() for r in self.robots.values()],
                "timeline": [e.to_dict() for e in self.timeline[-20:]]}

    def start(self) -> None:
        """Prepare every robot (in parallel: a simulated world takes seconds to spawn), then start
        all control loops on one common tick grid."""
        errors: list[BaseException] = []

        def prepare(r: RobotRunner) -> None:
            try:
                r.prepare()
            except BaseException as exc:  # noqa: BLE001 - re-raised below, in the caller's thread
                errors.append(exc)

        threads = [threading.Thread(target=prepare, args=(r,)) for r in self.robots.values()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            for r in self.robots.values():
                r.arm.close()
            raise errors[0]
        t0 = now_ns() + min(r.period_ns for r in self.robots.values())
        for r in self.robots.values():
            r.run(t0)
        threading.Thread(target=self._monitor, name="monitor", daemon=True).start()
        self.events.add("", "info", f"running {len(self.robots)} robot(s): {', '.join(self.robots)}")

    def _monitor(self) -> None:
        """The threads' watchdog: a control thread that died (an SDK that exits it) is a fault."""
        while not self.closed.wait(MONITOR_PERIOD_S):
            for r in self.robots.values():
                r.check_threads()

    def close(self) -> None:
        self.closed.set()
        for r in self.robots.values():
            r.close()
        if self._timeline_file is not None:
            self._timeline_file.close()
            self._timeline_file = None
