"""Health checks of recorded episodes, and the summary of a folder of them
(``mirrorlimb info DIR``).

One pass over each file (:class:`EpisodeScan`) finds what a dataset curator wants to know
before training on an episode: whether the file is torn, whether the recorder dropped messages,
whether commands, states or frames hold non-finite values (stored as null), and whether an input
stream or the control tick stalled for longer than a threshold. The task text and the outcome
come from the ``mirrorlimb`` metadata record (``task``, ``outcome`` as a JSON object such as
``{"success": true, "time_to_success_s": 12.3}``) and ``/task`` events, when the episode has
them; older episodes say "unknown".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

import orjson

from mirrorlimb.episodes.reader import EpisodeReader, open_reader
from mirrorlimb.episodes.writer import STATS_METADATA_NAME
from mirrorlimb.errors import MirrorlimbError

#: Default longest acceptable pause in a stream, ms.
DEFAULT_GAP_MS: Final = 100.0
#: Topics whose messages never carry null legitimately: a null there was a NaN or an infinity.
FINITE_TOPICS: Final = ("/command/joints", "/state/joints", "/tf", "/target/left", "/target/right")
TICK_TOPIC: Final = "/command/joints"
TASK_TOPIC: Final = "/task"
UNKNOWN: Final = "unknown"


@dataclasses.dataclass(frozen=True)
class Outcome:
    """An episode's task and outcome, from its metadata (None where the episode has none).

    ``outcome`` is the parsed ``outcome`` JSON object; ``success`` its ``success`` when that is a
    boolean; ``error`` says why an ``outcome`` entry could not be used.
    """

    task: str | None
    outcome: dict[str, Any] | None
    success: bool | None
    time_to_success_s: float | None
    error: str | None = None


def outcome_of(metadata: Mapping[str, str]) -> Outcome:
    """Task text and outcome from a ``mirrorlimb`` metadata record; never raises."""
    task = metadata.get("task")
    task = task if isinstance(task, str) and task.strip() else None
    raw = metadata.get("outcome")
    if raw is None or raw == "":
        return Outcome(task, None, None, None)
    try:
        parsed = orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        return Outcome(task, None, None, None, f"outcome is not JSON ({exc}): {raw[:80]!r}")
    if not isinstance(parsed, dict):
        return Outcome(task, None, None, None, f"outcome is not a JSON object: {raw[:80]!r}")
    success = parsed.get("success")
    tts = parsed.get("time_to_success_s")
    tts_s = float(tts) if isinstance(tts, (int, float)) and _is_number(tts) else None
    return Outcome(task, parsed, success if isinstance(success, bool) else None, tts_s)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def task_event_label(msg: Any) -> str:
    """A short label of one ``/task`` message: its event name, or the message itself."""
    if isinstance(msg, dict):
        for key in ("event", "name", "type", "kind", "phase", "label"):
            v = msg.get(key)
            if isinstance(v, str) and v:
                return v
        text = orjson.dumps(msg).decode()
    else:
        text = str(msg)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclasses.dataclass
class _Stream:
    """Arrival times of one stream, reduced to its gaps as they come."""

    last_ns: int | None = None
    count: int = 0
    gaps: int = 0
    longest_ns: int = 0
    longest_at_ns: int = 0

    def add(self, t_ns: int, gap_ns: int) -> None:
        self.count += 1
        if self.last_ns is not None:
            dt = t_ns - self.last_ns
            if dt > gap_ns:
                self.gaps += 1
                if dt > self.longest_ns:
                    self.longest_ns, self.longest_at_ns = dt, self.last_ns
        if self.last_ns is None or t_ns > self.last_ns:
            self.last_ns = t_ns


class EpisodeScan:
    """The checks of one episode, fed message by message in file order.

    ``gap_ms`` is the longest pause that is not a gap: in each ``/input/raw`` source (by
    ``recv_ns``) and in the control tick (``/command/joints`` log times). Call :meth:`feed`
    for every message, then :meth:`result` with the reader (for its metadata and state).
    """

    def __init__(self, gap_ms: float = DEFAULT_GAP_MS) -> None:
        if not (math.isfinite(gap_ms) and gap_ms > 0):
            raise ValueError(f"gap_ms {gap_ms!r} must be a positive number of ms")
        self.gap_ms = float(gap_ms)
        self._gap_ns = int(gap_ms * 1e6)
        self.t_first_ns: int | None = None
        self.t_last_ns: int | None = None
        self.messages = 0
        self.counts: dict[str, int] = {}
        self.streams: dict[str, _Stream] = {}
        self.nonfinite: dict[str, int] = {}
        self.missed_ticks = 0
        self.missed_tick_runs: list[tuple[int, int]] = []
        self._last_tick: int | None = None
        self.task_events: list[tuple[int, str]] = []

    def feed(self, topic: str, t_ns: int, data: bytes, msg: Any = None) -> None:
        """One message: ``data`` its JSON bytes, ``msg`` the parsed message if the caller has it."""
        self.messages += 1
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self.t_first_ns is None or t_ns < self.t_first_ns:
            self.t_first_ns = t_ns
        if self.t_last_ns is None or t_ns > self.t_last_ns:
            self.t_last_ns = t_ns
        if topic in FINITE_TOPICS and b"null" in data:
            self.nonfinite[topic] = self.nonfinite.get(topic, 0) + 1
        if topic == "/input/raw":
            msg = _parsed(data, msg)
            if isinstance(msg, dict) and isinstance(msg.get("recv_ns"), int):
                name = f"/input/raw {msg.get('source', '?')}"
                self.streams.setdefault(name, _Stream()).add(msg["recv_ns"], self._gap_ns)
        elif topic == TICK_TOPIC:
            self.streams.setdefault("control tick", _Stream()).add(t_ns, self._gap_ns)
            msg = _parsed(data, msg)
            tick = msg.get("tick") if isinstance(msg, dict) else None
            if isinstance(tick, int) and not isinstance(tick, bool):
                last = self._last_tick
                if last is not None and tick > last + 1:
                    self.missed_ticks += tick - last - 1
                    self.missed_tick_runs.append((last + 1, tick - 1))
                self._last_tick = tick if last is None else max(last, tick)
        elif topic == TASK_TOPIC:
            self.task_events.append((t_ns, task_event_label(_parsed(data, msg))))

    def seconds(self, t_ns: int) -> float:
        """``t_ns`` as seconds since the episode's first message."""
        return (t_ns - (self.t_first_ns or 0)) / 1e9

    def warnings(self, reader: EpisodeReader) -> list[dict[str, str]]:
        """``[{kind, detail}]``: torn, dropped, missed_ticks, clamped, nonfinite, gap, outcome."""
        out: list[dict[str, str]] = []
        if reader.truncated:
            why = reader.truncation or "no footer"
            out.append(_warn("torn", f"torn file ({why}); summarised up to the cut"))
        stats = reader.records.get(STATS_METADATA_NAME, {})
        dropped = _json_counts(stats.get("dropped_by_topic"))
        if dropped:
            out.append(_warn("dropped", f"recorder dropped {_total(dropped)} messages", dropped))
        if self.missed_ticks:
            runs = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in self.missed_tick_runs[:5])
            more = ", ..." if len(self.missed_tick_runs) > 5 else ""
            out.append(
                _warn(
                    "missed_ticks",
                    f"{self.missed_ticks} control ticks missing from {TICK_TOPIC} "
                    f"(ticks {runs}{more})",
                )
            )
        clamped = _json_counts(stats.get("clamped_log_time"))
        if clamped:
            out.append(
                _warn("clamped", f"{_total(clamped)} log times went backwards (clamped)", clamped)
            )
        if self.nonfinite:
            out.append(
                _warn(
                    "nonfinite",
                    f"{_total(self.nonfinite)} messages with non-finite values (null)",
                    self.nonfinite,
                )
            )
        for name, st in sorted(self.streams.items()):
            if st.gaps:
                out.append(
                    _warn(
                        "gap",
                        f"{name}: {st.gaps} gap{'s' if st.gaps > 1 else ''} "
                        f"> {self.gap_ms:g} ms, longest {st.longest_ns / 1e6:.0f} ms "
                        f"at {self.seconds(st.longest_at_ns):.2f} s",
                    )
                )
        outcome = outcome_of(reader.metadata)
        if outcome.error:
            out.append(_warn("outcome", outcome.error))
        return out

    def result(self, reader: EpisodeReader) -> dict[str, Any]:
        """The JSON-ready survey of the episode (see :func:`survey_episode`)."""
        meta = reader.metadata
        outcome = outcome_of(meta)
        first, last = self.t_first_ns, self.t_last_ns
        return {
            "file": str(reader.path),
            "name": reader.path.name,
            "size_bytes": reader.path.stat().st_size,
            "complete": reader.complete,
            "truncated": reader.truncated,
            "truncation": reader.truncation,
            "robot": meta.get("robot"),
            "version": meta.get("version"),
            "start_time_utc": meta.get("start_time_utc"),
            "episode_index": meta.get("episode_index"),
            "duration_s": 0.0 if first is None or last is None else (last - first) / 1e9,
            "messages": self.messages,
            "topics": dict(sorted(self.counts.items())),
            "task": outcome.task,
            "outcome": outcome.outcome,
            "success": outcome.success,
            "time_to_success_s": outcome.time_to_success_s,
            "task_events": [
                {"t_s": round(self.seconds(t), 6), "event": label} for t, label in self.task_events
            ],
            "warnings": self.warnings(reader),
        }


def _parsed(data: bytes, msg: Any) -> Any:
    if msg is not None:
        return msg
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return None


def _json_counts(text: str | None) -> dict[str, int]:
    if not text:
        return {}
    try:
        doc = orjson.loads(text)
    except orjson.JSONDecodeError:
        return {}
    if not isinstance(doc, dict):
        return {}
    return {str(k): int(v) for k, v in doc.items() if isinstance(v, int) and v > 0}


def _total(counts: Mapping[str, int]) -> int:
    return sum(counts.values())


def _warn(kind: str, detail: str, by_topic: Mapping[str, int] | None = None) -> dict[str, str]:
    if by_topic:
        detail += " (" + ", ".join(f"{k} {v}" for k, v in sorted(by_topic.items())) + ")"
    return {"kind": kind, "detail": detail}


def survey_episode(path: str | Path, gap_ms: float = DEFAULT_GAP_MS) -> dict[str, Any]:
    """One episode: file state, robot, duration, task, outcome, task events and warnings.

    ``warnings`` is a list of ``{kind, detail}``; ``kind`` is ``torn``, ``dropped`` (the
    recorder's own count, in episodes that have it), ``missed_ticks`` (holes in the
    ``/command/joints`` tick numbers), ``clamped``, ``nonfinite`` (null in a topic that never
    holds one legitimately), ``gap`` (a pause longer than ``gap_ms`` in an input source or the
    control tick) or ``outcome`` (an ``outcome`` entry that is not a JSON object). Works on torn
    files; raises RecordingError if the file cannot be read at all.
    """
    reader = open_reader(path)
    scan = EpisodeScan(gap_ms)
    for topic, t_ns, data in reader.messages():
        scan.feed(topic, t_ns, data)
    return scan.result(reader)


def survey_folder(folder: str | Path, gap_ms: float = DEFAULT_GAP_MS) -> dict[str, Any]:
    """Every ``*.mcap`` in ``folder`` (not recursive), and totals over them.

    A file that cannot be read at all is listed in ``unreadable`` and as a warning, never
    raised; a torn file is surveyed up to its cut and warned about. ``success_rate`` is over
    the episodes whose outcome says ``success`` true or false (None when there is none).
    """
    root = Path(folder)
    files = sorted(p for p in root.glob("*.mcap") if p.is_file())
    episodes: list[dict[str, Any]] = []
    unreadable: list[dict[str, str]] = []
    warnings: list[dict[str, str]] = []
    for p in files:
        try:
            ep = survey_episode(p, gap_ms)
        except (MirrorlimbError, OSError) as exc:
            unreadable.append({"file": p.name, "error": str(exc)})
            warnings.append({"file": p.name, "kind": "unreadable", "detail": str(exc)})
            continue
        episodes.append(ep)
        warnings.extend({"file": p.name, **w} for w in ep["warnings"])
    durations = [ep["duration_s"] for ep in episodes]
    robots: dict[str, int] = {}
    tasks: dict[str, int] = {}
    outcomes = {"success": 0, "failure": 0, UNKNOWN: 0}
    for ep in episodes:
        robot = ep["robot"] or UNKNOWN
        robots[robot] = robots.get(robot, 0) + 1
        task = ep["task"] or UNKNOWN
        tasks[task] = tasks.get(task, 0) + 1
        key = UNKNOWN if ep["success"] is None else "success" if ep["success"] else "failure"
        outcomes[key] += 1
    known = outcomes["success"] + outcomes["failure"]
    return {
        "folder": str(root),
        "files": len(files),
        "count": len(episodes),
        "torn": sum(1 for ep in episodes if ep["truncated"]),
        "total_duration_s": float(sum(durations)),
        "duration_s": {
            "min": min(durations) if durations else None,
            "mean": sum(durations) / len(durations) if durations else None,
            "max": max(durations) if durations else None,
        },
        "robots": dict(sorted(robots.items())),
        "tasks": dict(sorted(tasks.items())),
        "outcomes": outcomes,
        "success_rate": outcomes["success"] / known if known else None,
        "gap_ms": gap_ms,
        "episodes": episodes,
        "unreadable": unreadable,
        "warnings": warnings,
    }


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def _outcome_cell(ep: Mapping[str, Any]) -> str:
    if ep["success"] is None:
        return UNKNOWN if ep["outcome"] is None else "no success field"
    text = "success" if ep["success"] else "failure"
    if ep["success"] and ep["time_to_success_s"] is not None:
        text += f" {ep['time_to_success_s']:.1f} s"
    return text


def format_folder(s: Mapping[str, Any]) -> str:
    """The human-readable text of a :func:`survey_folder` result."""
    n = s["count"]
    head = f"{s['files']} .mcap files: {n} episodes"
    if s["torn"]:
        head += f", {s['torn']} torn"
    if s["unreadable"]:
        head += f", {len(s['unreadable'])} unreadable"
    lines = [f"folder    {s['folder']}   {head}"]
    d = s["duration_s"]
    if n:
        lines.append(
            f"duration  total {s['total_duration_s']:.1f} s   per episode min {d['min']:.1f} s, "
            f"mean {d['mean']:.1f} s, max {d['max']:.1f} s"
        )
    counts = ", ".join(f"{k} {v}" for k, v in s["robots"].items()) or "none"
    lines.append(f"robots    {counts}")
    counts = ", ".join(f"{k} {v}" for k, v in s["tasks"].items()) or "none"
    lines.append(f"tasks     {counts}")
    o = s["outcomes"]
    known = o["success"] + o["failure"]
    if known:
        lines.append(
            f"success   {o['success']} of {known} with an outcome "
            f"({100.0 * s['success_rate']:.1f} %), {o[UNKNOWN]} unknown"
        )
    else:
        lines.append("success   unknown (no episode has an outcome)")
    if n:
        lines += [
            "",
            f"{'episode':<36}{'robot':<10}{'duration':>10}  {'state':<10}{'task':<26}outcome",
        ]
        for ep in s["episodes"]:
            lines.append(
                f"{_clip(ep['name'], 35):<36}{_clip(ep['robot'] or UNKNOWN, 9):<10}"
                f"{ep['duration_s']:>8.2f} s  {'torn' if ep['truncated'] else 'complete':<10}"
                f"{_clip(ep['task'] or UNKNOWN, 25):<26}{_outcome_cell(ep)}"
            )
    warnings = s["warnings"]
    lines.append("")
    if warnings:
        lines.append(f"warnings  {len(warnings)}")
        lines += [f"  {w['file']}: {w['kind']}: {w['detail']}" for w in warnings]
    else:
        lines.append(f"warnings  none (gap threshold {s['gap_ms']:g} ms)")
    return "\n".join(lines)


__all__ = [
    "DEFAULT_GAP_MS",
    "EpisodeScan",
    "Outcome",
    "format_folder",
    "outcome_of",
    "survey_episode",
    "survey_folder",
    "task_event_label",
]
