"""``mirrorlimb report``: one self-contained HTML page of figures about one recorded episode.

:func:`collect` reads the episode once into plain arrays (:class:`EpisodeData`);
:func:`build_figures` draws them with matplotlib's object API on the Agg canvas (no pyplot, no
display, no global backend switch); :func:`render_html` puts the PNGs into the page as base64
``data:`` URIs, so the file opens anywhere with nothing beside it. Every figure is always
drawn: where its data is missing it says "no data" and why, and the page lists what was absent.

Times on every axis are seconds since the episode's first message.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as dt
import html
import io
import math
import tomllib
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
from matplotlib.axes import Axes
from matplotlib.axis import XAxis, YAxis
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator
from numpy.typing import NDArray

from mirrorlimb.episodes.reader import EpisodeReader, open_reader
from mirrorlimb.episodes.survey import DEFAULT_GAP_MS, EpisodeScan, outcome_of
from mirrorlimb.errors import MirrorlimbError, RecordingError
from mirrorlimb.robots.spec import HandSpec

F64 = NDArray[np.float64]

#: Gate checks in the order the gate applies them, and the message key of each.
GATE_CHECKS: Final[tuple[tuple[str, str], ...]] = (
    ("finite", "finite"),
    ("fresh", "fresh"),
    ("jump_pos", "jump_pos_pass"),
    ("l3", "l3_pass"),
    ("l1", "l1_pass"),
    ("l2", "l2_pass"),
    ("l4", "l4_pass"),
)
#: A gap in a time series longer than this breaks its line, s.
LINE_BREAK_S: Final = 0.1
#: The wrist plots show at least this much of each axis, m.
WRIST_MIN_SPAN_M: Final = 0.02
FIG_DPI: Final = 100
SIDES: Final = ("left", "right")

_C_PASS: Final = "#43a047"
_C_FAIL: Final = "#e53935"
_C_HELD: Final = "#fb8c00"
_C_NONE: Final = "#c4c4c4"
_C_JITTER: Final = "#f4a3a0"
_C_EVENT: Final = "#6a1b9a"
_AXES_XYZ: Final = ("x", "y", "z")


# ---------------------------------------------------------------------------------------------
# data


@dataclasses.dataclass
class Samples:
    """A time series being read: times (s since the episode start) and rows of values."""

    t_s: list[float] = dataclasses.field(default_factory=list)
    rows: list[Sequence[float]] = dataclasses.field(default_factory=list)

    def add(self, t_s: float, row: Sequence[float]) -> None:
        self.t_s.append(t_s)
        self.rows.append(row)

    def __len__(self) -> int:
        return len(self.t_s)

    def arrays(self, width: int) -> tuple[F64, F64]:
        """``(t (n,), values (n, width))``; a missing value is NaN."""
        t = np.asarray(self.t_s, dtype=np.float64)
        v = np.full((len(self.rows), width), np.nan)
        for i, row in enumerate(self.rows):
            v[i, : len(row)] = [np.nan if x is None else x for x in row[:width]]
        return t, v


@dataclasses.dataclass
class GateTrack:
    """One gate stream's decisions (an arm, or ``<side>_hand``)."""

    t_s: list[float] = dataclasses.field(default_factory=list)
    execute: list[bool] = dataclasses.field(default_factory=list)
    checks: list[tuple[bool | None, ...]] = dataclasses.field(default_factory=list)
    reasons: dict[str, int] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class EpisodeData:
    """What the report draws, read from one episode (see :func:`collect`)."""

    path: Path
    reader: EpisodeReader
    scan: EpisodeScan
    sides: tuple[str, ...]
    wrist: dict[str, Samples]
    target: dict[str, Samples]
    objects: dict[str, Samples]
    gate: dict[str, GateTrack]
    latency_ms: dict[str, list[float]]
    input_recv_s: dict[str, list[float]]
    closure: dict[str, dict[str, Samples]]
    closure_note: str | None
    events: list[tuple[float, str]]
    gap_ms: float

    @property
    def duration_s(self) -> float:
        first, last = self.scan.t_first_ns, self.scan.t_last_ns
        return 0.0 if first is None or last is None else (last - first) / 1e9


def _xyz(v: Any) -> tuple[float, float, float] | None:
    if not isinstance(v, dict):
        return None
    out = tuple(v.get(k) for k in _AXES_XYZ)
    if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in out):
        return (float(out[0]), float(out[1]), float(out[2]))  # type: ignore[arg-type]
    return None


def _number(v: Any) -> float | None:
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    return None


def _closure_button(config_text: str | None) -> int:
    """``teleop.closure_button`` of the recorded configuration (0, the trigger, if unknown)."""
    if not config_text:
        return 0
    try:
        doc = tomllib.loads(config_text)
    except tomllib.TOMLDecodeError:
        return 0
    v = doc.get("teleop", {}).get("closure_button", 0)
    return v if isinstance(v, int) and not isinstance(v, bool) and v >= 0 else 0


def _robot_hands(robot: str | None) -> tuple[tuple[str, ...], dict[str, HandSpec], str | None]:
    """Arm sides and hand specs of the recorded robot, or why they are unknown."""
    from mirrorlimb.robots import parse_robot_toml, robot_folder

    if not robot:
        return (), {}, "the episode names no robot"
    try:
        definition = parse_robot_toml(robot, robot_folder(robot))
    except MirrorlimbError as exc:
        return (), {}, f"robot {robot!r} is not defined here ({exc})"
    sides = tuple(a.name for a in definition.arms)
    return sides, {h.name: h for h in definition.hands}, None


class _ClosureMap:
    """Hand closure 0..1 from a joint vector, as ``Pipeline.hand_closure`` measures it: the mean
    over the hand's joints of where each sits between open and closed, clipped to [0, 1]."""

    def __init__(self, hand: HandSpec, joint_names: Sequence[str]) -> None:
        index = {n: i for i, n in enumerate(joint_names)}
        missing = [n for n in hand.joint_names if n not in index]
        if missing:
            raise KeyError(f"joints {missing} of the {hand.name} hand are not in joint_names")
        idx = np.array([index[n] for n in hand.joint_names], dtype=np.intp)
        lo = np.asarray(hand.open_q_rad, dtype=np.float64)
        span = np.asarray(hand.closed_q_rad, dtype=np.float64) - lo
        mask = np.abs(span) > 1e-9
        if lo.size != idx.size or not np.any(mask):
            raise KeyError(f"the {hand.name} hand has no open/closed span")
        self.idx, self.lo, self.span, self.mask = idx[mask], lo[mask], span[mask], mask

    def __call__(self, q: Sequence[Any]) -> float | None:
        if len(q) <= int(self.idx.max()):
            return None
        vals = [q[i] for i in self.idx]
        if any(v is None for v in vals):
            return None
        frac = (np.asarray(vals, dtype=np.float64) - self.lo) / self.span
        return float(np.mean(np.clip(frac, 0.0, 1.0)))


def collect(path: str | Path, gap_ms: float = DEFAULT_GAP_MS) -> EpisodeData:
    """Read one episode into the series the report draws. Torn files read up to the cut.

    Raises RecordingError (naming the file) if it is missing or not an MCAP file.
    """
    reader = open_reader(path)
    scan = EpisodeScan(gap_ms)
    wrist: dict[str, Samples] = {}
    target: dict[str, Samples] = {}
    objects: dict[str, Samples] = {}
    gate: dict[str, GateTrack] = {}
    latency: dict[str, list[float]] = {}
    recv: dict[str, list[int]] = {}
    cmd_q: list[tuple[int, list[Any]]] = []
    meas_q: list[tuple[int, list[Any]]] = []
    trigger: dict[str, list[tuple[int, float]]] = {}
    names_in_file: list[str] | None = None
    raw_t: dict[str, list[tuple[int, Any]]] = {"wrist": [], "target": [], "obj": [], "gate": []}
    closure_button: int | None = None

    for topic, t_ns, data in reader.messages():
        if topic.startswith("/camera/"):
            scan.feed(topic, t_ns, data)
            continue
        try:
            msg = orjson.loads(data)
        except orjson.JSONDecodeError:
            msg = None
        scan.feed(topic, t_ns, data, msg)
        if not isinstance(msg, dict):
            continue
        if topic == "/tf":
            for tr in msg.get("transforms") or ():
                if isinstance(tr, dict):
                    raw_t["wrist"].append((t_ns, tr))
        elif topic.startswith("/target/"):
            raw_t["target"].append((t_ns, (topic[len("/target/") :], msg)))
        elif topic == "/gate":
            raw_t["gate"].append((t_ns, msg))
        elif topic == "/ik":
            v = _number(msg.get("solve_time_ms"))
            if v is not None:
                latency.setdefault("ik.solve_time_ms", []).append(v)
            arms = msg.get("arms")
            if isinstance(arms, dict):
                for arm, sol in arms.items():
                    ns = _number(sol.get("solve_ns")) if isinstance(sol, dict) else None
                    if ns is not None:
                        latency.setdefault(f"ik.{arm}.solve_time_ms", []).append(ns / 1e6)
        elif topic == "/metrics":
            for key, v in msg.items():
                x = _number(v)
                if key.endswith("_ms") and x is not None:
                    latency.setdefault(f"metrics.{key}", []).append(x)
        elif topic == "/input/raw":
            r = msg.get("recv_ns")
            if isinstance(r, int):
                recv.setdefault(str(msg.get("source", "?")), []).append(r)
        elif topic == "/command/joints":
            q = msg.get("position")
            if isinstance(q, list):
                cmd_q.append((t_ns, q))
            if names_in_file is None and isinstance(msg.get("names"), list):
                names_in_file = [str(n) for n in msg["names"]]
        elif topic == "/state/joints":
            q = msg.get("position")
            if isinstance(q, list):
                meas_q.append((t_ns, q))
        elif topic == "/input/handle":
            if closure_button is None:
                closure_button = _closure_button(reader.metadata.get("config"))
            for ctl in msg.get("data") or ():
                if not isinstance(ctl, dict):
                    continue
                buttons = ctl.get("buttons") or []
                if closure_button < len(buttons) and isinstance(buttons[closure_button], dict):
                    v = _number(buttons[closure_button].get("value"))
                    if v is not None:
                        trigger.setdefault(str(ctl.get("handedness")), []).append((t_ns, v))

    t0 = scan.t_first_ns or 0

    def sec(t_ns: int) -> float:
        return (t_ns - t0) / 1e9

    for t_ns, tr in raw_t["wrist"]:
        child = str(tr.get("child_frame_id", ""))
        p = _xyz(tr.get("translation"))
        if p is None:
            continue
        if child.startswith("object/"):
            objects.setdefault(child[len("object/") :], Samples()).add(sec(t_ns), p)
        elif child.endswith("_wrist"):
            wrist.setdefault(child[: -len("_wrist")], Samples()).add(sec(t_ns), p)
    for t_ns, (side, msg) in raw_t["target"]:
        pose = msg.get("pose")
        p = _xyz(pose.get("position")) if isinstance(pose, dict) else None
        if p is not None:
            target.setdefault(side, Samples()).add(sec(t_ns), p)
    for t_ns, msg in raw_t["gate"]:
        track = gate.setdefault(str(msg.get("arm", "?")), GateTrack())
        track.t_s.append(sec(t_ns))
        track.execute.append(msg.get("execute") is True)
        track.checks.append(
            tuple(v if isinstance(v := msg.get(k), bool) else None for _, k in GATE_CHECKS)
        )
        reason = str(msg.get("reason", "?"))
        track.reasons[reason] = track.reasons.get(reason, 0) + 1

    meta = reader.metadata
    robot_sides, hands, note = _robot_hands(meta.get("robot"))
    seen = {*wrist, *target}
    sides = robot_sides or tuple(s for s in SIDES if s in seen) or SIDES
    joint_names = names_in_file
    if "joint_names" in meta:
        try:
            listed = orjson.loads(meta["joint_names"])
            if isinstance(listed, list):
                joint_names = [str(n) for n in listed]
        except orjson.JSONDecodeError:
            pass
    closure: dict[str, dict[str, Samples]] = {}
    for side in sorted({*hands, *trigger} & set(SIDES)):
        per = closure.setdefault(side, {})
        hand = hands.get(side)
        if hand is not None and joint_names:
            try:
                fn = _ClosureMap(hand, joint_names)
            except KeyError as exc:
                note = str(exc)
            else:
                for label, qs in (("commanded", cmd_q), ("measured", meas_q)):
                    s = per.setdefault(label, Samples())
                    for t_ns, q in qs:
                        c = fn(q)
                        if c is not None:
                            s.add(sec(t_ns), (c,))
        elif hand is not None:
            note = "the episode has no joint names (metadata joint_names)"
        if side in trigger:
            s = per.setdefault("input trigger", Samples())
            for t_ns, v in trigger[side]:
                s.add(sec(t_ns), (v,))
    return EpisodeData(
        path=reader.path,
        reader=reader,
        scan=scan,
        sides=sides,
        wrist=wrist,
        target=target,
        objects=objects,
        gate=dict(sorted(gate.items(), key=lambda kv: _gate_order(kv[0]))),
        latency_ms=dict(sorted(latency.items(), key=lambda kv: _latency_order(kv[0]))),
        input_recv_s={k: [sec(t) for t in sorted(v)] for k, v in sorted(recv.items())},
        closure=closure,
        closure_note=note,
        events=[(sec(t), label) for t, label in scan.task_events],
        gap_ms=gap_ms,
    )


def _latency_order(name: str) -> int:
    """Whole tick and input-to-command first, then the stages as /metrics lists them (insertion
    order is kept by the stable sort), then the IK's own solve times."""
    first = ["metrics.tick_duration_ms", "metrics.input_to_command_ms"]
    if name in first:
        return first.index(name)
    return 2 if name.startswith("metrics.") else 3


def _gate_order(name: str) -> tuple[int, str]:
    order = ["left", "right", "left_hand", "right_hand"]
    return (order.index(name) if name in order else len(order), name)


# ---------------------------------------------------------------------------------------------
# figures


@dataclasses.dataclass(frozen=True)
class ReportFigure:
    """One drawn figure: ``png`` bytes; ``absent`` what it lacked (empty when complete)."""

    key: str
    title: str
    png: bytes
    has_data: bool
    absent: tuple[str, ...] = ()


def _new_figure(height_in: float, width_in: float = 11.0) -> Figure:
    return Figure(figsize=(width_in, height_in), dpi=FIG_DPI, layout="constrained")


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI, facecolor="white")
    return buf.getvalue()


def _no_data(key: str, title: str, absent: Sequence[str]) -> ReportFigure:
    fig = _new_figure(2.2)
    fig.suptitle(title, fontsize=13)
    ax = fig.add_subplot()
    ax.set_axis_off()
    ax.text(
        0.5,
        0.5,
        "no data\n" + "\n".join(absent),
        ha="center",
        va="center",
        fontsize=11,
        color="#555555",
        transform=ax.transAxes,
    )
    return ReportFigure(key, title, _png(fig), False, tuple(absent))


def _with_breaks(t: F64, v: F64, gap_s: float = LINE_BREAK_S) -> tuple[F64, F64]:
    """Insert a NaN row wherever consecutive samples are more than ``gap_s`` apart, so a line
    plot does not bridge a pause (an arm released, a stream gone)."""
    if t.size < 2:
        return t, v
    cut = np.nonzero(np.diff(t) > gap_s)[0] + 1
    if cut.size == 0:
        return t, v
    t2 = np.insert(t, cut, np.nan)
    v2 = np.insert(v, cut, np.nan, axis=0)
    return t2, v2


def _min_span(ax: Axes, values: F64, span: float) -> None:
    """Show at least ``span`` on the y axis in plain numbers: an arm at rest moves by 1e-12 m,
    which matplotlib would otherwise blow up to full height with an offset label."""
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return
    lo, hi = float(finite.min()), float(finite.max())
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - 0.5 * span, mid + 0.5 * span)


def _mark_events(ax: Axes, data: EpisodeData, labels: bool) -> None:
    """The ``/task`` events as vertical lines, with their names above the axes if ``labels``."""
    close_s = 0.06 * max(data.duration_s, 1e-3)
    last_s, level = -math.inf, 0
    for t_s, label in data.events:
        ax.axvline(t_s, color=_C_EVENT, linestyle="--", linewidth=1.0, alpha=0.8)
        if labels:  # above the axes, clear of the data and the legend; close ones staggered
            level = level + 1 if t_s - last_s < close_s and level < 2 else 0
            last_s = t_s
            ax.annotate(
                label,
                xy=(t_s, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(0, 2 + 9 * level),
                textcoords="offset points",
                va="bottom",
                ha="center",
                fontsize=8,
                color=_C_EVENT,
            )


def _time_limits(data: EpisodeData, axes: Iterable[Axes]) -> None:
    for ax in axes:
        ax.set_xlim(0.0, max(data.duration_s, 1e-3))


def wrist_figure(data: EpisodeData, side: str) -> ReportFigure:
    """Measured wrist (``/tf`` ``<side>_wrist``) against the target (``/target/<side>``): x, y,
    z (m) over time, and the distance between them (mm) where both exist."""
    title = f"Wrist position vs target: {side} arm"
    absent = []
    if len(data.wrist.get(side, ())) == 0:
        absent.append(f"/tf {side}_wrist (measured wrist)")
    if len(data.target.get(side, ())) == 0:
        absent.append(f"/target/{side} (the arm was never engaged with a target)")
    if len(absent) == 2:
        return _no_data(f"wrist_{side}", title, absent)
    fig = _new_figure(8.0)
    fig.suptitle(title, fontsize=13)
    axes = fig.subplots(4, 1, sharex=True)
    tw, vw = data.wrist[side].arrays(3) if side in data.wrist else (np.zeros(0), np.zeros((0, 3)))
    tt, vt = data.target[side].arrays(3) if side in data.target else (np.zeros(0), np.zeros((0, 3)))
    for i, name in enumerate(_AXES_XYZ):
        ax = axes[i]
        if tw.size:
            ax.plot(*_with_breaks(tw, vw[:, i]), color="#1565c0", lw=1.6, label="measured (/tf)")
        if tt.size:
            ax.plot(
                *_with_breaks(tt, vt[:, i]),
                color="#ef6c00",
                lw=1.2,
                ls="--",
                label=f"target (/target/{side})",
            )
        ax.set_ylabel(f"{name} (m)")
        ax.grid(True, alpha=0.3)
        _min_span(ax, np.concatenate([vw[:, i], vt[:, i]]), WRIST_MIN_SPAN_M)
        _mark_events(ax, data, labels=i == 0)
    axes[0].legend(loc="upper right", fontsize=9)
    err_ax = axes[3]
    if tw.size and tt.size:
        # each measured sample against the target sample nearest in time (within 15 ms)
        after = np.searchsorted(tt, tw)
        hi = np.minimum(after, tt.size - 1)
        lo = np.maximum(after - 1, 0)
        j = np.where(np.abs(tt[hi] - tw) < np.abs(tt[lo] - tw), hi, lo)
        near = np.abs(tt[j] - tw) <= 0.015
        err = np.where(near, np.linalg.norm(vw - vt[j], axis=1) * 1e3, np.nan)
        err_ax.plot(*_with_breaks(tw, err), color="#6d4c41", lw=1.4)
    else:
        err_ax.text(
            0.5,
            0.5,
            "no data: " + "; ".join(absent),
            ha="center",
            va="center",
            transform=err_ax.transAxes,
            color="#555555",
        )
        err_ax.set_yticks([])
    err_ax.set_ylabel("|target - wrist| (mm)")
    err_ax.set_xlabel("time (s)")
    err_ax.grid(True, alpha=0.3)
    _mark_events(err_ax, data, labels=False)
    _time_limits(data, axes)
    return ReportFigure(f"wrist_{side}", title, _png(fig), True, tuple(absent))


def _segments(t: F64, state: Sequence[Any], width: F64) -> dict[Any, list[tuple[float, float]]]:
    """Runs of equal ``state`` as ``{state: [(start_s, width_s)]}``."""
    out: dict[Any, list[tuple[float, float]]] = {}
    i = 0
    n = len(state)
    while i < n:
        j = i
        while j + 1 < n and state[j + 1] == state[i] and t[j + 1] - t[j] <= 2 * width[j] + 1e-9:
            j += 1
        out.setdefault(state[i], []).append((float(t[i]), float(t[j] - t[i] + width[j])))
        i = j + 1
    return out


_JITTER_CHECKS: Final = frozenset({"l1", "l2"})
_DECISION_COLOURS: Final = {
    "executed": _C_PASS,
    "held": _C_HELD,
    "rejected_jitter": _C_JITTER,
    "rejected_jump": _C_FAIL,
}


def _decision(execute: bool, checks: Sequence[bool | None]) -> str:
    """``executed``, ``held`` (no check failed), ``rejected_jump`` (a jump check or the finite
    check failed) or ``rejected_jitter`` (only the l1/l2 deadband failed). ``fresh`` is not a
    check that fails: a tick without a new sample holds."""
    if execute:
        return "executed"
    failed = {name for (name, _), c in zip(GATE_CHECKS, checks, strict=True) if c is False}
    failed.discard("fresh")
    if not failed:
        return "held"
    return "rejected_jitter" if failed <= _JITTER_CHECKS else "rejected_jump"


def gate_figure(data: EpisodeData) -> ReportFigure:
    """Per gate stream, one row for the decision (executed, held, rejected) and one per check
    (passed, failed, not evaluated), over time."""
    title = "Gate decisions per tick (/gate)"
    if not data.gate:
        return _no_data("gate", title, ["/gate (no gate decisions)"])
    n = len(data.gate)
    fig = _new_figure(1.0 + 2.3 * n)
    fig.suptitle(title, fontsize=13)
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
    rows = ["decision", *(name for name, _ in GATE_CHECKS)]
    for ax, (arm, track) in zip(axes, data.gate.items(), strict=True):
        t = np.asarray(track.t_s)
        dt_s = np.diff(t)
        typical = float(np.median(dt_s)) if dt_s.size else 0.01
        # a decision lasts until the next one; a pause longer than LINE_BREAK_S stays blank
        width = np.append(np.minimum(dt_s, LINE_BREAK_S), typical)
        decision = [_decision(e, c) for e, c in zip(track.execute, track.checks, strict=True)]
        y = len(rows) - 1
        for state, segs in _segments(t, decision, width).items():
            ax.broken_barh(segs, (y - 0.4, 0.8), facecolors=_DECISION_COLOURS[state])
        for k, (name, _) in enumerate(GATE_CHECKS):
            y = len(rows) - 2 - k
            col = [c[k] for c in track.checks]
            for state, segs in _segments(t, col, width).items():
                if name == "fresh":  # no new sample is a hold, not a failed check
                    colour = _C_PASS if state is True else _C_NONE
                else:
                    colour = _C_PASS if state is True else _C_FAIL if state is False else _C_NONE
                ax.broken_barh(segs, (y - 0.4, 0.8), facecolors=colour)
        ax.set_yticks(range(len(rows)), list(reversed(rows)))
        ax.set_ylim(-0.6, len(rows) - 0.4)
        ex = sum(track.execute)
        rj = sum(1 for d in decision if d.startswith("rejected"))
        ax.set_title(
            f"{arm}: {len(t)} decisions, {ex} executed, {len(t) - ex - rj} held, "
            f"{rj} rejected by a check",
            fontsize=10,
            loc="left",
            pad=14 if data.events else 6,  # room for the event labels under the title
        )
        _mark_events(ax, data, labels=ax is axes[0])
    axes[-1].set_xlabel("time (s)")
    _time_limits(data, axes)
    from matplotlib.patches import Patch

    handles = [
        Patch(color=_C_PASS, label="executed / check passed"),
        Patch(color=_C_HELD, label="held, no check failed (no new sample, stale, ramp)"),
        Patch(color=_C_JITTER, label="rejected by jitter (l1, l2)"),
        Patch(color=_C_FAIL, label="rejected by jump (finite, jump_pos, l3, l4) / check failed"),
        Patch(color=_C_NONE, label="not evaluated / no new sample"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize=9)
    return ReportFigure("gate", title, _png(fig), True)


def _plain_log(ax: Axes, which: str, decades: float = 1.0) -> None:
    """Log scale on the ``"x"`` or ``"y"`` axis with plain decimal labels and no minor labels
    (mathtext tick labels cost seconds per figure). ``decades`` the data spans: 1-2-5 ticks
    over up to two decades, powers of ten beyond (so labels do not collide)."""
    if which == "x":
        ax.set_xscale("log")
        axis: XAxis | YAxis = ax.xaxis
        subs = (1.0, 2.0, 5.0) if decades <= 2.0 else (1.0,)
        axis.set_major_locator(LogLocator(base=10.0, subs=subs))
    else:
        ax.set_yscale("log")
        axis = ax.yaxis
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_locator(NullLocator())


def latency_figure(data: EpisodeData) -> ReportFigure:
    """A histogram per timing: ``/ik`` solve times and every ``*_ms`` number in ``/metrics``."""
    title = "Per-stage latency (/ik solve times, /metrics *_ms)"
    series = {k: v for k, v in data.latency_ms.items() if v}
    if not series:
        return _no_data("latency", title, ["/ik solve_time_ms and /metrics *_ms values"])
    ncols = 3
    nrows = math.ceil(len(series) / ncols)
    fig = _new_figure(0.6 + 2.4 * nrows)
    fig.suptitle(title, fontsize=13)
    axes = np.atleast_1d(fig.subplots(nrows, ncols)).ravel()
    for ax, (name, values) in zip(axes, series.items(), strict=False):
        arr = np.asarray(values)
        p50, p99, hi = np.percentile(arr, 50), np.percentile(arr, 99), float(arr.max())
        positive = arr[arr > 0]
        zeros = arr.size - positive.size
        note = f", {zeros} at 0 (not shown)" if zeros else ""
        ax.set_title(f"{name}\nn {arr.size}, max {hi:.3f} ms{note}", fontsize=9)
        # log-spaced bins: the body (tens of us) and the tail (ms) on one axis
        if positive.size:
            lo = float(positive.min())
            top = max(hi, lo * 1.01)
            ax.hist(positive, bins=np.geomspace(lo, top, 41), color="#5c6bc0")
            _plain_log(ax, "x", math.log10(top / lo))
        for v, style, label in ((p50, "-", "p50"), (p99, "--", "p99")):
            if v > 0:
                ax.axvline(
                    v,
                    color="#212121" if label == "p50" else _C_FAIL,
                    lw=1.0,
                    ls=style,
                    label=f"{label} {v:.3f}",
                )
        _plain_log(ax, "y")
        ax.set_xlabel("ms (log scale)")
        ax.set_ylabel("count")
        ax.legend(fontsize=7, loc="best")
        ax.grid(True, alpha=0.3)
    for ax in axes[len(series) :]:
        ax.set_axis_off()
    return ReportFigure("latency", title, _png(fig), True)


def input_figure(data: EpisodeData) -> ReportFigure:
    """Per ``/input/raw`` source: arrivals per second, and the time between arrivals."""
    title = "Input streams: rate and gaps (/input/raw receive times)"
    streams = {k: np.asarray(v) for k, v in data.input_recv_s.items() if len(v) >= 2}
    if not streams:
        return _no_data("input", title, ["/input/raw (fewer than two payloads per source)"])
    fig = _new_figure(6.5)
    fig.suptitle(title, fontsize=13)
    ax_rate, ax_gap = fig.subplots(2, 1, sharex=True)
    bin_s = 0.25
    end = max(data.duration_s, bin_s)
    edges = np.arange(0.0, end + bin_s, bin_s)
    for name, t in streams.items():
        counts, _ = np.histogram(t, bins=edges)
        span = float(t[-1] - t[0])
        mean_hz = (t.size - 1) / span if span > 0 else 0.0
        ax_rate.stairs(counts / bin_s, edges, label=f"{name} (mean {mean_hz:.0f} Hz)", lw=1.4)
        dt_ms = np.diff(t) * 1e3
        ax_gap.plot(t[1:], np.maximum(dt_ms, 1e-3), ".", ms=3, label=name)
    ax_rate.set_ylabel(f"rate (Hz, {bin_s:g} s bins)")
    ax_rate.legend(fontsize=9, loc="upper right")
    ax_rate.grid(True, alpha=0.3)
    ax_gap.axhline(data.gap_ms, color=_C_FAIL, ls="--", lw=1.0, label=f"gap ({data.gap_ms:g} ms)")
    ax_gap.set_yscale("log")
    ax_gap.set_ylabel("time since previous (ms)")
    ax_gap.set_xlabel("time (s)")
    ax_gap.legend(fontsize=9, loc="lower left", ncols=len(streams) + 1)
    ax_gap.grid(True, alpha=0.3, which="both")
    for ax in (ax_rate, ax_gap):
        _mark_events(ax, data, labels=ax is ax_rate)
    _time_limits(data, (ax_rate, ax_gap))
    return ReportFigure("input", title, _png(fig), True)


def closure_figure(data: EpisodeData) -> ReportFigure:
    """Per hand: commanded and measured closure (from the joints) and the controller trigger."""
    title = "Hand closure (0 open, 1 closed)"
    hands = {s: per for s, per in data.closure.items() if any(len(x) for x in per.values())}
    absent = [data.closure_note] if data.closure_note else []
    if not hands:
        return _no_data("closure", title, absent or ["hand joints or controller triggers"])
    fig = _new_figure(1.0 + 2.6 * len(hands))
    fig.suptitle(title, fontsize=13)
    axes = np.atleast_1d(fig.subplots(len(hands), 1, sharex=True))
    styles = {
        "commanded": {"color": "#ef6c00", "ls": "--", "lw": 1.3},
        "measured": {"color": "#1565c0", "ls": "-", "lw": 1.6},
        "input trigger": {"color": "#9e9e9e", "ls": "-", "lw": 5.0, "alpha": 0.4},
    }
    for ax, (side, per) in zip(axes, hands.items(), strict=True):
        for label in ("input trigger", "measured", "commanded"):  # bottom to top
            s = per.get(label)
            if s is not None and len(s):
                t, v = s.arrays(1)
                ax.plot(*_with_breaks(t, v[:, 0]), label=label, **styles[label])  # type: ignore[arg-type]
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(f"{side} closure (0-1)")
        ax.legend(fontsize=9, loc="upper right")
        ax.grid(True, alpha=0.3)
        _mark_events(ax, data, labels=ax is axes[0])
    axes[-1].set_xlabel("time (s)")
    _time_limits(data, axes)
    return ReportFigure("closure", title, _png(fig), True, tuple(absent))


def objects_figure(data: EpisodeData) -> ReportFigure:
    """Height (world z, m) of each scene object over time, from ``/tf`` ``object/<name>``."""
    title = "Object heights (/tf object/<name>)"
    if not data.objects:
        return _no_data("objects", title, ["/tf object/<name> frames (no objects recorded)"])
    fig = _new_figure(4.5)
    fig.suptitle(title, fontsize=13)
    ax = fig.add_subplot()
    for name, s in sorted(data.objects.items()):
        t, v = s.arrays(3)
        ax.plot(*_with_breaks(t, v[:, 2], 1.0), lw=1.6, label=name)
    ax.set_ylabel("height z (m, world)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=9, loc="upper right")
    ax.grid(True, alpha=0.3)
    _mark_events(ax, data, labels=True)
    _time_limits(data, (ax,))
    return ReportFigure("objects", title, _png(fig), True)


def build_figures(data: EpisodeData) -> list[ReportFigure]:
    """Every figure of the report, in page order (one "no data" figure where data is missing)."""
    figs = [wrist_figure(data, side) for side in data.sides]
    figs += [
        gate_figure(data),
        latency_figure(data),
        input_figure(data),
        closure_figure(data),
        objects_figure(data),
    ]
    return figs


# ---------------------------------------------------------------------------------------------
# page


_CSS: Final = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1150px; color: #212121; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; }
table { border-collapse: collapse; } td, th { padding: 2px 12px 2px 0; text-align: left; }
th { color: #616161; font-weight: normal; } td.n { text-align: right; }
figure { margin: 1.5em 0; } img { max-width: 100%; border: 1px solid #e0e0e0; }
.warn { color: #b71c1c; } .absent { color: #616161; }
"""


def _when(ns: str | None) -> str:
    if not ns:
        return "unknown"
    try:
        t = dt.datetime.fromtimestamp(int(ns) / 1e9, tz=dt.UTC)
    except (ValueError, OverflowError, OSError):
        return "unknown"
    return t.strftime("%Y-%m-%d %H:%M:%S UTC")


def absent_data(data: EpisodeData, figures: Sequence[ReportFigure]) -> list[str]:
    """What the episode lacked, figure by figure, then the task events."""
    absent = [a for f in figures for a in f.absent]
    if not data.events:
        absent.append("/task events (none recorded)")
    return absent


def _rows(pairs: Iterable[tuple[str, str]]) -> str:
    return "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in pairs)


def render_html(data: EpisodeData, figures: Sequence[ReportFigure]) -> str:
    """The whole page as one string (figures inline as ``data:image/png;base64``)."""
    meta = data.reader.metadata
    outcome = outcome_of(meta)
    outcome_text = "unknown" if outcome.outcome is None else orjson.dumps(outcome.outcome).decode()
    state = (
        "complete"
        if data.reader.complete
        else (f"TORN ({data.reader.truncation or 'no footer'}): shown up to the cut")
    )
    header = _rows(
        [
            ("file", str(data.path)),
            ("state", state),
            ("robot", meta.get("robot", "unknown")),
            ("version", meta.get("version", "unknown")),
            ("started", _when(meta.get("start_time_ns"))),
            ("duration", f"{data.duration_s:.3f} s"),
            ("messages", str(data.scan.messages)),
            ("task", outcome.task or "unknown"),
            ("outcome", outcome_text),
        ]
    )
    warnings = data.scan.warnings(data.reader)
    absent = absent_data(data, figures)
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>MirrorLimb report: {html.escape(data.path.name)}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>Episode report: {html.escape(data.path.name)}</h1>",
        f"<table>{header}</table>",
        "<h2>Warnings</h2>",
    ]
    if warnings:
        parts.append("<ul>")
        parts += [
            f'<li class="warn">{html.escape(w["kind"])}: {html.escape(w["detail"])}</li>'
            for w in warnings
        ]
        parts.append("</ul>")
    else:
        parts.append(f"<p>none (gap threshold {data.gap_ms:g} ms)</p>")
    parts.append('<h2>Absent data</h2><ul id="absent">')
    parts += [f'<li class="absent">{html.escape(a)}</li>' for a in absent] or ["<li>none</li>"]
    parts.append("</ul><h2>Figures</h2>")
    for f in figures:
        b64 = base64.b64encode(f.png).decode("ascii")
        parts.append(
            f'<figure id="fig-{f.key}" data-has-data="{str(f.has_data).lower()}">'
            f'<img alt="{html.escape(f.title)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{html.escape(f.title)}</figcaption></figure>"
        )
    parts.append("<h2>Task events (/task)</h2>")
    if data.events:
        parts.append("<table><tr><th>time (s)</th><th>event</th></tr>")
        parts += [
            f'<tr><td class="n">{t:.3f}</td><td>{html.escape(label)}</td></tr>'
            for t, label in data.events
        ]
        parts.append("</table>")
    else:
        parts.append("<p>none recorded</p>")
    parts.append("<h2>Topics</h2><table><tr><th>topic</th><th>messages</th></tr>")
    parts += [
        f'<tr><td>{html.escape(k)}</td><td class="n">{n}</td></tr>'
        for k, n in sorted(data.scan.counts.items())
    ]
    parts.append("</table></body></html>")
    return "\n".join(parts)


@dataclasses.dataclass(frozen=True)
class ReportResult:
    """What :func:`write_report` wrote."""

    out: Path
    figures: tuple[ReportFigure, ...]
    absent: tuple[str, ...]
    warnings: tuple[dict[str, str], ...]


def write_report(
    episode: str | Path,
    out: str | Path,
    *,
    allow_torn: bool = False,
    gap_ms: float = DEFAULT_GAP_MS,
) -> ReportResult:
    """Render the report of ``episode`` to the HTML file ``out``.

    A torn episode (no footer: the recorder was killed) raises RecordingError naming it,
    unless ``allow_torn``, which reports what was read before the cut. A missing or non-MCAP
    file, or an ``out`` that cannot be written, raises RecordingError naming the file.
    """
    data = collect(episode, gap_ms)
    if data.reader.truncated and not allow_torn:
        raise RecordingError(
            f"{data.path} is torn ({data.reader.truncation or 'no footer'}); "
            "--allow-torn reports the part before the cut"
        )
    figures = build_figures(data)
    page = render_html(data, figures)
    target = Path(out)
    try:
        target.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise RecordingError(f"cannot write the report {target}: {exc}") from exc
    return ReportResult(
        target,
        tuple(figures),
        tuple(absent_data(data, figures)),
        tuple(data.scan.warnings(data.reader)),
    )
