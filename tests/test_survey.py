"""Episode health checks and folder summaries: `mirrorlimb info DIR`."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import pytest

from mcap_files import torn_copy, write_mcap
from mirrorlimb import cli
from mirrorlimb.config import RecordConfig
from mirrorlimb.episodes.reader import open_reader, read_episode
from mirrorlimb.episodes.survey import outcome_of, survey_episode, survey_folder, task_event_label
from mirrorlimb.episodes.writer import STATS_METADATA_NAME, Recorder
from mirrorlimb.errors import RecordingError

DEMO = Path(__file__).parent / "data" / "demo_episode.mcap"
TICK_NS = 10_000_000


def _record(
    folder: Path,
    n_ticks: int = 50,
    metadata: dict[str, Any] | None = None,
    skip_ticks: tuple[int, ...] = (),
    pause_after: int | None = None,
    nan_state_at: int | None = None,
    unknown_topic: bool = False,
    chunk_bytes: int = 256 * 1024,
) -> Path:
    """A real recorder episode of ``n_ticks`` 100 Hz ticks (command, state, raw UDP input)."""
    rec = Recorder(
        RecordConfig(dir=str(folder), chunk_bytes=chunk_bytes),
        robot="g1_dex",
        config_text="",
        version="0.1.0",
    )
    path = rec.start(metadata=metadata)
    t = 1_000_000_000
    for k in range(n_ticks):
        t += TICK_NS
        if pause_after is not None and k == pause_after + 1:
            t += 240_000_000  # the control loop and the input stalled for a quarter second
        if k not in skip_ticks:
            rec.write("/command/joints", t, {"position": [0.1, 0.2], "tick": k})
        q = [math.nan, 0.2] if k == nan_state_at else [0.1, 0.2]
        rec.write("/state/joints", t, {"position": q})
        rec.write_raw("udp", t - 1_000_000, b"\x01\x02")
    if unknown_topic:
        rec.write("/not/a/topic", t, {"x": 1})  # refused and counted as dropped
    rec.stop()
    return path


# ---------------------------------------------------------------------------------------------
# task and outcome


@pytest.mark.parametrize(
    ("meta", "task", "success", "tts", "error"),
    [
        ({}, None, None, None, None),
        ({"task": "pick the cube"}, "pick the cube", None, None, None),
        ({"outcome": '{"success": true, "time_to_success_s": 12.3}'}, None, True, 12.3, None),
        ({"outcome": '{"success": false}'}, None, False, None, None),
        ({"outcome": '{"success": "yes"}'}, None, None, None, None),  # not a boolean: unknown
        ({"outcome": '{"success": true'}, None, None, None, "not JSON"),
        ({"outcome": "[true]"}, None, None, None, "not a JSON object"),
        ({"task": "  ", "outcome": ""}, None, None, None, None),
    ],
)
def test_read_outcome(
    meta: dict[str, str], task: str | None, success: bool | None, tts: float | None, error: str
) -> None:
    o = outcome_of(meta)
    assert (o.task, o.success, o.time_to_success_s) == (task, success, tts)
    assert (o.error is None) if error is None else (error in (o.error or ""))


def test_task_event_labels() -> None:
    assert task_event_label({"event": "grasped", "t": 1}) == "grasped"
    assert task_event_label({"type": "success"}) == "success"
    assert task_event_label({"x": 1}) == '{"x":1}'
    assert task_event_label("lifted") == "lifted"
    assert task_event_label({"note": "n" * 100}).endswith("...")


# ---------------------------------------------------------------------------------------------
# reader: every metadata record, merged `mirrorlimb` records, the recorder's loss counts


def test_reader_merges_mirrorlimb_records_and_keeps_the_stats_record(tmp_path: Path) -> None:
    path = write_mcap(
        tmp_path / "ep.mcap",
        [("/metrics", 5, {"tick_duration_ms": 1.0})],
        metadata=[("mirrorlimb", {"robot": "g1_dex", "task": "pick"})],
        end_metadata=[
            ("mirrorlimb", {"outcome": '{"success": true}'}),
            (STATS_METADATA_NAME, {"dropped_by_topic": '{"/gate": 2}'}),
        ],
    )
    reader = open_reader(path)
    list(reader.messages())
    assert reader.metadata == {"robot": "g1_dex", "task": "pick", "outcome": '{"success": true}'}
    assert reader.records[STATS_METADATA_NAME] == {"dropped_by_topic": '{"/gate": 2}'}
    ep = survey_episode(path)
    assert ep["success"] is True and ep["task"] == "pick"
    assert [w["kind"] for w in ep["warnings"]] == ["dropped"]
    assert "recorder dropped 2 messages (/gate 2)" in ep["warnings"][0]["detail"]


def test_recorder_writes_its_losses_when_the_episode_finishes(tmp_path: Path) -> None:
    path = _record(tmp_path, n_ticks=5, unknown_topic=True)
    reader = open_reader(path)
    list(reader.messages())
    stats = {k: json.loads(v) for k, v in reader.records[STATS_METADATA_NAME].items()}
    assert stats["dropped_by_topic"] == {"/not/a/topic": 1}
    assert stats["written_by_topic"]["/command/joints"] == 5
    ep = survey_episode(path)
    assert [w["kind"] for w in ep["warnings"]] == ["dropped"]
    assert "(/not/a/topic 1)" in ep["warnings"][0]["detail"]
    # the extra record does not disturb plain readers
    assert sum(1 for _ in read_episode(path)) == 15


# ---------------------------------------------------------------------------------------------
# warnings of one episode


def test_a_clean_episode_has_no_warnings(tmp_path: Path) -> None:
    ep = survey_episode(_record(tmp_path))
    assert ep["warnings"] == []
    assert ep["complete"] and ep["duration_s"] == pytest.approx(49 * TICK_NS / 1e9 + 0.001)
    assert ep["task"] is None and ep["outcome"] is None and ep["success"] is None


def test_missed_ticks_gaps_and_nonfinite_values_are_warned_about(tmp_path: Path) -> None:
    path = _record(tmp_path, skip_ticks=(20, 21, 22, 30), pause_after=40, nan_state_at=7)
    warnings = {w["kind"]: w["detail"] for w in survey_episode(path)["warnings"]}
    assert set(warnings) == {"missed_ticks", "nonfinite", "gap"}
    assert warnings["missed_ticks"] == (
        "4 control ticks missing from /command/joints (ticks 20-22, 30)"
    )
    assert warnings["nonfinite"] == "1 messages with non-finite values (null) (/state/joints 1)"
    # both the tick and the UDP stream paused for 250 ms after tick 40
    gaps = [w["detail"] for w in survey_episode(path)["warnings"] if w["kind"] == "gap"]
    assert len(gaps) == 2
    assert gaps[0].startswith("/input/raw udp: 1 gap > 100 ms, longest 250 ms at 0.40 s")
    assert gaps[1].startswith("control tick: 1 gap > 100 ms, longest 250 ms")
    # a larger threshold accepts the pause
    kinds = {w["kind"] for w in survey_episode(path, gap_ms=300)["warnings"]}
    assert kinds == {"missed_ticks", "nonfinite"}


def test_a_torn_episode_is_surveyed_up_to_the_cut(tmp_path: Path) -> None:
    torn = torn_copy(
        _record(tmp_path / "rec", n_ticks=400, chunk_bytes=4096), tmp_path / "torn.mcap"
    )
    ep = survey_episode(torn)
    assert ep["truncated"] and not ep["complete"]
    assert ep["warnings"][0]["kind"] == "torn"
    assert 0 < ep["messages"] < 1200


# ---------------------------------------------------------------------------------------------
# folders


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """Three episodes (success, failure, an older one without task), a torn copy, junk."""
    d = tmp_path / "episodes"
    ok = _record(
        d,
        n_ticks=51,
        metadata={"task": "pick the cube", "outcome": {"success": True, "time_to_success_s": 0.4}},
    )
    _record(d, n_ticks=101, metadata={"task": "pick the cube", "outcome": {"success": False}})
    _record(d, n_ticks=201)
    torn_copy(ok, d / "torn_copy.mcap", 0.5)
    (d / "junk.mcap").write_bytes(b"not an episode")
    (d / "notes.txt").write_text("ignored: not .mcap")
    return d


def test_folder_totals_tasks_success_and_warnings(folder: Path) -> None:
    s = survey_folder(folder)
    assert s["files"] == 5 and s["count"] == 4 and s["torn"] == 1
    assert [u["file"] for u in s["unreadable"]] == ["junk.mcap"]
    assert s["robots"] == {"g1_dex": 4}
    assert s["tasks"] == {"pick the cube": 3, "unknown": 1}  # the torn copy keeps its metadata
    assert s["outcomes"] == {"success": 2, "failure": 1, "unknown": 1}
    assert s["success_rate"] == pytest.approx(2 / 3)
    complete = [ep["duration_s"] for ep in s["episodes"] if ep["complete"]]
    assert sorted(complete) == pytest.approx([0.501, 1.001, 2.001])
    assert s["total_duration_s"] == pytest.approx(sum(ep["duration_s"] for ep in s["episodes"]))
    by_file = {(w["file"], w["kind"]) for w in s["warnings"]}
    assert by_file == {("junk.mcap", "unreadable"), ("torn_copy.mcap", "torn")}
    assert "not an MCAP file" in s["unreadable"][0]["error"]


def test_info_dir_prints_the_folder_and_json(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["info", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "5 .mcap files: 4 episodes, 1 torn, 1 unreadable" in out
    assert "tasks     pick the cube 3, unknown 1" in out
    assert "success   2 of 3 with an outcome (66.7 %), 1 unknown" in out
    assert "torn_copy.mcap: torn: torn file" in out
    assert "junk.mcap: unreadable:" in out
    lines = [ln for ln in out.splitlines() if ln.startswith("g1_dex_")]
    assert len(lines) == 3 and "success 0.4 s" in lines[0] and "failure" in lines[1]
    assert lines[2].split()[-2:] == ["unknown", "unknown"]

    assert cli.main(["info", "--json", "--gap-ms", "50", str(folder)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["count"] == 4 and doc["gap_ms"] == 50.0


def test_info_dir_on_an_empty_folder_and_bad_gap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["info", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "0 .mcap files: 0 episodes" in out and "success   unknown" in out
    with pytest.raises(SystemExit):
        cli.main(["info", "--gap-ms", "-5", str(tmp_path)])
    assert "not a positive number of ms" in capsys.readouterr().err


def test_info_file_still_works_and_shows_the_task(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["info", str(DEMO)]) == 0
    out = capsys.readouterr().out
    # the checked-in session moves the arms and resets the scene: the can is never placed
    assert "state     complete" in out and "task      put the can on the plate   failure" in out
    assert re.search(r"gate      \d+ decisions", out)


def test_info_file_shows_task_and_outcome(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    meta = {"task": "stack", "outcome": {"success": True, "time_to_success_s": 3.25}}
    path = _record(tmp_path, n_ticks=3, metadata=meta)
    assert cli.main(["info", str(path)]) == 0
    assert "task      stack   success in 3.2 s" in capsys.readouterr().out


def test_survey_of_a_missing_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"missing\.mcap"):
        survey_episode(tmp_path / "missing.mcap")
