"""Screenshots of the scene in the headset page for docs/web.md (docs/img/scene-*.png).

Usage: python scripts/scene_screenshots.py [--out docs/img] [--robot g1_dex]

A real daemon on 127.0.0.1, the real page in headless chromium with the iwer emulator; the
2D page is hidden so the picture shows what the emulated headset's left and right eyes draw.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.transport.web import HEADLESS_CHROMIUM_ARGS

TOKEN = "screenshot-token"
_HIDE_2D = (
    "for (const e of document.querySelectorAll('body > h1, body > section, body > fieldset'))"
    " e.style.visibility = 'hidden';"
)


def _daemon(robot: str, record_dir: Path) -> tuple[Daemon, asyncio.AbstractEventLoop]:
    cfg = config.load(
        overrides={
            "robot": robot,
            "server.host": "127.0.0.1",
            "server.port": 0,
            "server.token": TOKEN,
            "udp.host": "127.0.0.1",
            "udp.port": 0,
            "record.dir": str(record_dir),
            "record.camera_rate_hz": 0.0,
        }
    )
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    d = Daemon(cfg, out=io.StringIO())
    asyncio.run_coroutine_threadsafe(d.start(), loop).result(600)
    return d, loop


def _open(browser: Any, port: int, place: str) -> Any:
    page = browser.new_page(viewport={"width": 1280, "height": 640})
    page.goto(f"https://127.0.0.1:{port}/?emulate=1&token={TOKEN}&place={place}")
    page.wait_for_selector("body[data-ready='true'][data-role='controller']")
    page.wait_for_selector("body[data-scene-loaded='true']", timeout=120000)
    page.click("#enter-xr")
    page.wait_for_selector("body[data-in-xr='true']", timeout=30000)
    page.evaluate(_HIDE_2D)
    return page


def _settle(page: Any, frames: int = 8) -> None:
    start = page.evaluate("window.__scene.summary().frames")
    deadline = time.monotonic() + 60
    while page.evaluate("window.__scene.summary().frames") < start + frames:
        if time.monotonic() > deadline:
            raise TimeoutError("the page stopped drawing")
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--robot", default="g1_dex")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        d, loop = _daemon(args.robot, Path(tmp) / "rec")
        try:
            assert d.web is not None
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=shutil.which("chromium"), args=list(HEADLESS_CHROMIUM_ARGS)
                )
                # front: the scene 1.2 m ahead, the robot facing the operator
                page = _open(browser, d.web.port, "front")
                _settle(page)
                page.screenshot(path=str(args.out / "scene-front.png"))
                page.close()
                # overlay: the right arm engaged; the robot's wrist is drawn at the controller
                page = _open(browser, d.web.port, "overlay")
                right = "window.__xrDevice.controllers.right"
                page.evaluate(f"{right}.position.set(0.25, 1.2, -0.45)")
                _settle(page, 3)
                page.evaluate(f"{right}.updateButtonValue('squeeze', 1)")
                time.sleep(1.0)
                page.evaluate(f"{right}.position.set(0.25, 1.25, -0.55)")
                time.sleep(2.0)
                _settle(page)
                page.screenshot(path=str(args.out / "scene-overlay.png"))
                # the same, seen by a headset stepped back and to the left
                page.evaluate("window.__xrDevice.position.set(-0.6, 1.9, 0.9)")
                page.evaluate("window.__xrDevice.quaternion.set(-0.2, -0.25, -0.05, 0.95)")
                _settle(page)
                page.screenshot(path=str(args.out / "scene-overlay-side.png"))
                browser.close()
        finally:
            asyncio.run_coroutine_threadsafe(d.shutdown(), loop).result(60)
    print("\n".join(str(p) for p in sorted(args.out.glob("scene-*.png"))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
