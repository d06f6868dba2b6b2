"""``mirrorlimb info FILE|DIR``: summarise a recorded episode (also one cut short by a crash),
or every episode in a folder."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
from pathlib import Path
from typing import Any

from mirrorlimb.episodes.summary import summarize
from mirrorlimb.episodes.survey import DEFAULT_GAP_MS, format_folder, outcome_of, survey_folder


def positive_ms(text: str) -> float:
    """argparse type: a positive, finite number of ms."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number of ms")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--gap-ms",
        type=positive_ms,
        default=DEFAULT_GAP_MS,
        metavar="MS",
        help="DIR: a pause longer than this in an input stream or the tick is a warning "
        f"(default {DEFAULT_GAP_MS:g})",
    )


def _when(ns: str | None) -> str:
    if not ns:
        return "?"
    try:
        return dt.datetime.fromtimestamp(int(ns) / 1e9, tz=dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    except (ValueError, OverflowError, OSError):
        return "?"


def _task_line(meta: dict[str, Any]) -> str:
    o = outcome_of(meta)
    if o.success is None:
        result = "outcome unknown" if o.outcome is None else f"outcome {json.dumps(o.outcome)}"
    else:
        result = "success" if o.success else "failure"
        if o.time_to_success_s is not None:
            result += f" in {o.time_to_success_s:.1f} s"
    return f"{o.task or 'unknown'}   {result}"


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable text of a :func:`mirrorlimb.episodes.writer.summarize` result."""
    meta = s["metadata"]
    state = "complete" if s["complete"] else f"TRUNCATED ({s['truncation'] or 'no footer'})"
    lines = [
        f"file      {s['file']}",
        f"state     {state}",
        f"robot     {meta.get('robot', '?')}   version {meta.get('version', '?')}   "
        f"started {_when(meta.get('start_time_ns'))}",
        f"task      {_task_line(meta)}",
        f"duration  {s['duration_s']:.3f} s   messages {s['messages']}   "
        f"size {s['size_bytes'] / 1e6:.2f} MB",
        "",
        f"{'topic':<24}{'count':>9}{'rate_hz':>10}{'kB':>10}",
    ]
    for topic, st in s["topics"].items():
        lines.append(f"{topic:<24}{st['count']:>9}{st['rate_hz']:>10.1f}{st['bytes'] / 1e3:>10.1f}")
    gate = s["gate"]
    lines.append("")
    if gate["decisions"]:
        n = gate["decisions"]
        lines.append(
            f"gate      {n} decisions, {gate['executed']} executed, {gate['held']} held, "
            f"{gate['rejected']} rejected by a layer"
        )
        for layer, k in gate["rejected_by_layer"].items():
            lines.append(f"  {layer + ' failed':<22}{k:>9}  ({100.0 * k / n:.1f} %)")
        reasons = ", ".join(f"{r} {k}" for r, k in gate["by_reason"].items())
        lines.append(f"  reasons: {reasons}")
    else:
        lines.append("gate      no /gate messages")
    lines.append("")
    if s["latency_ms"]:
        lines.append(f"{'latency (ms)':<32}{'n':>8}{'p50':>9}{'p99':>9}{'max':>9}")
        for name, p in s["latency_ms"].items():
            lines.append(f"{name:<32}{p['n']:>8}{p['p50']:>9.3f}{p['p99']:>9.3f}{p['max']:>9.3f}")
    else:
        lines.append("latency   no /ik solve times or /metrics *_ms values")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if Path(args.file).is_dir():
        folder = survey_folder(args.file, getattr(args, "gap_ms", DEFAULT_GAP_MS))
        as_json = getattr(args, "json", False)
        print(json.dumps(folder, indent=2) if as_json else format_folder(folder))
        return 0
    summary = summarize(args.file)
    if getattr(args, "json", False):
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0
