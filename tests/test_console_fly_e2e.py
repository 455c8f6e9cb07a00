"""The operator console against a real ``revisit fly`` on loopback: sitl-lite (MAVLink over
UDP 127.0.0.1) + the camera node + the controller, the console joining the controller's
Zenoh listener, and Debian's chromium (Playwright, headless) clicking *pause*: the page
shows the accepted acknowledgement, the emulator holds (flight mode HOLD, the mission
index no longer advances, the vehicle stays put) and the result folder's log records the
command; an *abort* from the page then brings the vehicle home, landed and disarmed."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import numpy as np
import pytest

from test_fly_e2e_support import count_kind, harness, records, tiny_config, tiny_scene, when

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@contextlib.asynccontextmanager
async def console_page(server):
    """Start ``server`` (a ``ConsoleServer``) and open its page in Debian's headless chromium
    (Playwright, async); yields ``(page, errors)``; everything is closed afterwards."""
    from playwright.async_api import async_playwright

    pw = browser = None
    try:
        url = await server.start()
        pw = await async_playwright().start()
        browser = await pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = await browser.new_page(viewport={"width": 1200, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        await page.goto(url)
        await page.wait_for_selector("#link-state:has-text('console connected')", timeout=10000)
        yield page, errors
    finally:
        if browser is not None:
            await browser.close()
        if pw is not None:
            await pw.stop()
        await server.stop()


@pytest.mark.browser
async def test_console_pause_holds_the_emulator_during_a_real_flight(tmp_path: Path):
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (make sysdeps installs it)")

    from mission.console.server import ConsoleServer
    from mission.controller import FlyOptions, fly_async

    scene, cfg_path = tiny_scene(tmp_path / "scene"), tiny_config(tmp_path / "cfg.yaml")
    out = tmp_path / "flight"
    async with harness(scene, cfg_path) as h:
        # far more stops than the test lets it fly: only the operator's abort ends it
        flight = asyncio.create_task(fly_async(scene, h.cfg, out, yes=True, options=FlyOptions(max_stops=40),
                                               quiet=True))
        # the console reads the controller's own config: its listener becomes the console's endpoint
        server = ConsoleServer(h.cfg, port=0)
        try:
            async with console_page(server) as (page, errors):
                # live telemetry from the real controller reaches the page; one view captured
                # (planning, connection, upload and take-off come first: 90 s, as a CI run with
                # replays beside it on the 2 cores once needed more than 30)
                await page.wait_for_selector("#st-state:text-is('flying')", timeout=90000)
                await when(lambda: count_kind(out, "view") >= 1 or flight.done(), 30)
                assert not flight.done(), "the flight ended before the operator paused it"
                assert await page.locator("#bus-state").inner_text() == "bus connected"
                st = h.sim.state()
                assert st.armed and not st.landed and st.mode == "MISSION"

                # pause: confirm in the dialog, the controller's ack shows on the page
                await page.click("button[data-cmd='pause']")
                await page.wait_for_selector("#confirm[open]", timeout=5000)
                await page.click("#confirm-ok")
                await page.wait_for_selector("#ack.ok:has-text('pause: accepted')", timeout=10000)
                assert "state paused" in await page.locator("#ack").inner_text()
                # the emulator holds: HOLD mode, the mission no longer advances, the vehicle stays put
                await when(lambda: h.sim.state().mode == "HOLD", 10)
                held = h.sim.state()
                views = count_kind(out, "view")
                await asyncio.sleep(1.5)                  # 45 s of emulator time at x30
                now = h.sim.state()
                assert now.mode == "HOLD" and now.armed and not now.landed
                assert now.mission_current == held.mission_current
                assert np.hypot(now.north_m - held.north_m, now.east_m - held.east_m) < 1.0
                # the stop under way may finish its view; no further stop is flown while paused
                assert count_kind(out, "view") <= views + 1
                await page.wait_for_selector("#st-state:text-is('paused')", timeout=10000)
                # the result folder's log recorded the console's command
                await when(lambda: count_kind(out, "command") >= 1, 5)
                cmds = records(out, "command")
                assert [c["command"] for c in cmds] == ["pause"] and cmds[0]["source"] == "console"

                # abort from the page: return to launch, the flight ends landed
                await page.click("button[data-cmd='abort']")
                await page.wait_for_selector("#confirm[open]", timeout=5000)
                await page.click("#confirm-ok")
                await page.wait_for_selector("#ack.ok:has-text('abort: accepted')", timeout=10000)
                s = await asyncio.wait_for(flight, 45)
                assert errors == []
        finally:
            if not flight.done():
                flight.cancel()
                await asyncio.gather(flight, return_exceptions=True)
        st = h.sim.state()
        assert st.landed and not st.armed and np.hypot(st.north_m, st.east_m) < 1.5
    assert s["end_reason"].startswith("operator abort")
    assert [r["command"] for r in records(out, "command")] == ["pause", "abort"]


@pytest.mark.browser
async def test_console_shows_the_path_and_a_hull_during_a_rehearsal(tmp_path: Path):
    """`revisit rehearse` publishes the console topics: the page draws the prior path, the
    flown path and the change target / hull that the rehearsal's perception finds."""
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (make sysdeps installs it)")
    import yaml

    from mission.bus import free_tcp_port
    from mission.config import load_config
    from mission.console.server import ConsoleServer
    from mission.rehearsal import run_rehearsal

    scene, cfg_path = tiny_scene(tmp_path / "scene"), tiny_config(tmp_path / "cfg.yaml")
    cfg = yaml.safe_load(cfg_path.read_text())
    cfg["bus"] = {"mode": "peer", "listen": [f"tcp/127.0.0.1:{free_tcp_port()}"], "multicast_scouting": False}
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    server = ConsoleServer(load_config(cfg_path), port=0)  # joins the rehearsal's listener
    async with console_page(server) as (page, errors):
        rehearsal = asyncio.create_task(asyncio.to_thread(
            run_rehearsal, scene, cfg_path, tmp_path / "out", max_stops=24, quiet=True, report=False, watch=True))
        await page.wait_for_function(
            "(document.querySelector('#prior-path')?.getAttribute('points') || '').split(' ').filter(Boolean).length > 2",
            timeout=60000)
        await page.wait_for_function(
            "(document.querySelector('#target')?.getAttribute('points') || '').length > 0"
            " || document.querySelectorAll('#layer-hulls polygon.hull').length > 0", timeout=90000)
        summary = await rehearsal
        assert summary["views_flown"] > 0 and len(summary["changes"]) >= 1
        flown = await page.evaluate(
            "(document.querySelector('#flown-path')?.getAttribute('points') || '').split(' ').filter(Boolean).length")
        assert flown >= 2 and errors == []
