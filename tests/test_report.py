"""`mirrorlimb report`: a self-contained HTML page whose figures are real, non-empty images."""

from __future__ import annotations

import base64
import dataclasses
import io
import math
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from mcap_files import torn_copy, write_mcap
from mirrorlimb import cli
from mirrorlimb.config import RecordConfig
from mirrorlimb.episodes import topics as ms
from mirrorlimb.episodes.report import collect, objects_figure, write_report
from mirrorlimb.episodes.summary import summarize
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.errors import MirrorlimbError, RecordingError

DEMO = Path(__file__).parent / "data" / "demo_episode.mcap"
FIGURES = ["wrist_left", "wrist_right", "gate", "latency", "input", "closure", "objects"]


class _Page(HTMLParser):
    """The figures (id, has-data flag, PNG bytes), the absent-data items and all text."""

    def __init__(self) -> None:
        super().__init__()
        self.figures: dict[str, dict[str, Any]] = {}
        self.absent: list[str] = []
        self.text: list[str] = []
        self._figure: str | None = None
        self._in_absent = False
        self._in_li = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "figure":
            self._figure = str(a["id"]).removeprefix("fig-")
            self.figures[self._figure] = {"has_data": a["data-has-data"] == "true"}
        elif tag == "img" and self._figure is not None:
            src = str(a["src"])
            assert src.startswith("data:image/png;base64,"), src[:40]
            self.figures[self._figure]["png"] = base64.b64decode(src.split(",", 1)[1])
        elif tag == "ul" and a.get("id") == "absent":
            self._in_absent = True
        elif tag == "li" and self._in_absent:
            self._in_li = True
        elif tag in ("script", "link", "iframe"):
            raise AssertionError(f"the page is not self-contained: <{tag}>")

    def handle_endtag(self, tag: str) -> None:
        if tag == "figure":
            self._figure = None
        elif tag == "ul":
            self._in_absent = False
        elif tag == "li":
            self._in_li = False

    def handle_data(self, data: str) -> None:
        self.text.append(data)
        if self._in_li:
            self.absent.append(data)


def _page(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def _image(png: bytes) -> np.ndarray[Any, Any]:
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG"
    return np.asarray(img.convert("RGB"), dtype=np.int32)


def _coloured_fraction(rgb: np.ndarray[Any, Any]) -> float:
    """Share of pixels with a hue: data (lines, bars); axes, grid and text are grey."""
    return float(np.mean(rgb.max(axis=2) - rgb.min(axis=2) > 60))


def _check_images(page: _Page) -> None:
    for key, fig in page.figures.items():
        rgb = _image(fig["png"])
        h, w, _ = rgb.shape
        assert w >= 800 and h >= 200, (key, w, h)
        grey = rgb.mean(axis=2)
        assert np.mean(grey < 250) > 0.005 and grey.std() > 10, f"{key} is blank"
        if fig["has_data"]:
            assert _coloured_fraction(rgb) > 0.002, f"{key} draws no data"
        else:
            assert _coloured_fraction(rgb) == 0.0, f"{key} says no data but draws some"


# ---------------------------------------------------------------------------------------------
# a real episode


@pytest.fixture(scope="module")
def demo_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report") / "demo.html"
    write_report(DEMO, out)
    return out


def test_demo_report_has_every_figure_drawn(demo_report: Path) -> None:
    page = _page(demo_report)
    assert list(page.figures) == FIGURES
    _check_images(page)
    drawn = {k for k, f in page.figures.items() if f["has_data"]}
    assert drawn == set(FIGURES)  # the session's objects and its scene reset are drawn too
    assert page.absent == ["none"]
    text = " ".join(page.text)
    duration = summarize(DEMO)["duration_s"]
    assert "demo_episode.mcap" in text and "g1_dex" in text and f"{duration:.3f} s" in text
    assert "put the can on the plate" in text and "reset" in text


def test_the_gate_figure_shows_the_layers_that_failed(demo_report: Path) -> None:
    """The demo's gate holds most ticks in the deadband (l1/l2) and some in the joint ramp
    (l4): the figure must show the pass colour, the jump-fail colour and the jitter colour."""
    rgb = _image(_page(demo_report).figures["gate"]["png"])
    colours = {tuple(int(c[i : i + 2], 16) for i in (1, 3, 5)) for c in ("#43a047", "#e53935")}
    colours.add((0xF4, 0xA3, 0xA0))
    for colour in colours:
        assert np.any(np.all(rgb == colour, axis=2)), colour


# ---------------------------------------------------------------------------------------------
# episodes with objects and task events (the task issue's format), and without data


def _future_episode(path: Path, finish: bool = True) -> Path:
    msgs: list[tuple[str, int, dict[str, Any]]] = []
    t0 = 5_000_000_000
    for k in range(300):  # 3 s at 100 Hz
        t = t0 + k * 10_000_000
        s = k / 100
        x = 0.30 + 0.05 * math.sin(s)
        if k % 5 == 0:
            z_cube = 0.80 + (0.10 * (s - 1.5) if s > 1.5 else 0.0)
            rows = [
                ("world", "right_wrist", (x - 0.002, -0.15, 0.9), (0, 0, 0, 1)),
                ("world", "left_wrist", (0.30, 0.15, 0.9), (0, 0, 0, 1)),
                ("world", "object/cube", (0.35, -0.1, z_cube), (0, 0, 0, 1)),
            ]
            msgs.append(("/tf", t, ms.frame_transforms(t, rows)))
        msgs.append(
            ("/target/right", t, ms.pose_in_frame(t, "world", (x, -0.15, 0.9), (0, 0, 0, 1)))
        )
    for t_s, event in ((0.1, "start"), (1.2, "grasped"), (2.0, "lifted")):
        msgs.append(("/task", t0 + int(t_s * 1e9), {"event": event}))
    msgs.sort(key=lambda m: m[1])
    write_mcap(
        path,
        msgs,
        metadata=[("mirrorlimb", {"robot": "g1_dex", "version": "0.2.0", "task": "lift the cube"})],
        end_metadata=[("mirrorlimb", {"outcome": '{"success": true, "time_to_success_s": 2.0}'})],
    )
    return path


def test_objects_and_task_events(tmp_path: Path) -> None:
    ep = _future_episode(tmp_path / "future.mcap")
    out = write_report(ep, tmp_path / "future.html")
    page = _page(out.out)
    _check_images(page)
    drawn = {k for k, f in page.figures.items() if f["has_data"]}
    assert drawn == {"wrist_left", "wrist_right", "objects"}
    text = " ".join(page.text)
    assert "lift the cube" in text and '"time_to_success_s":2.0' in text
    assert "grasped" in text and "lifted" in text
    assert not any("/task" in a for a in page.absent)
    # the events are drawn as markers: the same figure without them is a different image
    data = collect(ep)
    assert [e for _, e in data.events] == ["start", "grasped", "lifted"]
    with_events = _image(objects_figure(data).png)
    without = _image(objects_figure(dataclasses.replace(data, events=[])).png)
    assert with_events.shape == without.shape and np.any(with_events != without)
    # the cube rises at 0.1 m/s after 1.5 s
    _, v = data.objects["cube"].arrays(3)
    assert v[0, 2] == pytest.approx(0.80) and v[-1, 2] == pytest.approx(0.945)


def test_an_episode_without_data_gives_no_data_figures(tmp_path: Path) -> None:
    rec = Recorder(RecordConfig(dir=str(tmp_path)), robot="g1_dex", config_text="", version="0.1.0")
    path = rec.start()
    for k in range(20):
        rec.write("/metrics", 1_000_000_000 + k * 10_000_000, {"tick_duration_ms": 1.0 + k})
    rec.stop()
    result = write_report(path, tmp_path / "empty.html")
    page = _page(result.out)
    assert list(page.figures) == FIGURES
    _check_images(page)
    assert {k for k, f in page.figures.items() if f["has_data"]} == {"latency"}
    absent = " | ".join(page.absent)
    for item in ("/tf left_wrist", "/target/right", "/gate", "/input/raw", "object/<name>"):
        assert item in absent
    assert list(result.absent) == page.absent


# ---------------------------------------------------------------------------------------------
# errors


def test_a_torn_episode_is_refused_unless_allowed(tmp_path: Path) -> None:
    torn = torn_copy(_future_episode(tmp_path / "whole.mcap"), tmp_path / "torn.mcap", 0.5)
    with pytest.raises(RecordingError, match=r"torn\.mcap is torn .*--allow-torn") as err:
        write_report(torn, tmp_path / "t.html")
    assert isinstance(err.value, MirrorlimbError)
    assert not (tmp_path / "t.html").exists()
    result = write_report(torn, tmp_path / "t.html", allow_torn=True)
    text = " ".join(_page(result.out).text)
    assert "TORN" in text
    assert result.warnings[0]["kind"] == "torn"


def test_missing_and_non_mcap_files_and_unwritable_output_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"cannot read episode .*nowhere\.mcap"):
        write_report(tmp_path / "nowhere.mcap", tmp_path / "x.html")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello")
    with pytest.raises(RecordingError, match=r"junk\.mcap is not an MCAP file"):
        write_report(junk, tmp_path / "x.html")
    ep = _future_episode(tmp_path / "ok.mcap")
    with pytest.raises(RecordingError, match=r"cannot write the report .*no_dir"):
        write_report(ep, tmp_path / "no_dir" / "x.html")


def test_report_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ep = _future_episode(tmp_path / "ok.mcap")
    out = tmp_path / "ok.html"
    assert cli.main(["report", str(ep), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert f"wrote {out}: 7 figures (3 with data)" in stdout and "absent: /gate" in stdout
    assert out.stat().st_size > 10_000
    assert cli.main(["report", str(tmp_path / "gone.mcap"), "--out", str(out)]) == 1
    assert "gone.mcap" in capsys.readouterr().err
