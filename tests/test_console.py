"""The operator console on loopback: a fake controller on a loopback zenoh session feeds it,
Debian's chromium (Playwright, headless) looks at the page and sends commands."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mission.bus import (Bus, Command, CommandAck, Frame, FrameMeta, HullMsg, Intrinsics, PlannerState,
                         PoseAtExposure, SiteInfo, ViewMsg, encode_jpeg, free_tcp_port, loopback_config)
from mission.config import ConsoleConfig, RevisitConfig
from mission.console.server import ConsoleError, ConsoleServer, check_bind
from mission.journal import Journal
from planning.scene import Geo

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


class ServerThread:
    """A ConsoleServer on its own asyncio loop in a thread (the browser runs in the test thread)."""

    def __init__(self, server: ConsoleServer) -> None:
        self.server = server
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self.server.start())
        except BaseException as exc:  # surfaced in start()
            self.error = exc
            self.ready.set()
            return
        self.ready.set()
        self.loop.run_forever()
        self.loop.run_until_complete(self.server.stop())
        self.loop.close()

    def start(self) -> str:
        self.thread.start()
        assert self.ready.wait(20), "console did not start"
        if self.error:
            raise self.error
        return self.server.url

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


def _connected(bus: Bus, timeout: float = 5.0) -> None:
    deadline = time.time() + timeout
    while not bus.session.info.peers_zid() and time.time() < deadline:
        time.sleep(0.02)
    assert bus.session.info.peers_zid(), "loopback zenoh peers did not connect"


@pytest.fixture
def live_console():
    """(fake controller bus, console url, commands the controller received)."""
    port = free_tcp_port()
    ctrl = Bus(loopback_config(port, listen=True))
    cfg = RevisitConfig(bus=loopback_config(port, listen=False), console=ConsoleConfig(port=free_tcp_port()))
    st = ServerThread(ConsoleServer(cfg))
    url = st.start()
    _connected(ctrl)
    received: list[Command] = []

    def on_cmd(cmd: Command) -> CommandAck:
        received.append(cmd)
        return CommandAck(id=cmd.id, command=cmd.command, accepted=True, state="paused" if cmd.command == "pause" else "flying",
                          message="holding position" if cmd.command == "pause" else "")

    ctrl.on_command(on_cmd)
    yield ctrl, url, received
    st.stop()
    ctrl.close()


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (make sysdeps installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


def _frame(view_id: int, seq: int) -> Frame:
    img = np.zeros((96, 128, 3), np.uint8)
    img[:, :64] = (220, 60, 40)
    img[30:60, 70:110] = (40, 200, 90)
    pose = PoseAtExposure.from_arrays(np.array([10.0, 20.0, 120.0]), np.diag([1.0, -1.0, -1.0]))
    meta = FrameMeta(view_id=view_id, seq=seq, timestamp=time.time(), pose=pose,
                     intrinsics=Intrinsics(width=128, height=96, fx=100, fy=100, cx=63.5, cy=47.5), source="test")
    return Frame.from_image(img, meta)


def _box_vertices(cx, cy, sx, sy, h):
    b = trimesh.creation.box((sx, sy, h))
    b.apply_translation((cx, cy, h / 2))
    return b


@pytest.mark.browser
def test_live_page_shows_path_hull_and_pause_round_trip(live_console, browser, box_bundle: Path, tmp_path: Path):
    from mission.console.server import site_from_bundle

    ctrl, url, received = live_console
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_selector("#link-state:has-text('console connected')", timeout=10000)

    site = site_from_bundle(box_bundle, image_px=256)  # T1 top view + footprints
    prior = [(-50.0, -50.0, 100.0), (50.0, -50.0, 100.0), (50.0, 50.0, 100.0), (-50.0, 50.0, 100.0)]
    box = _box_vertices(30, 25, 15, 10, 50)
    state = PlannerState(
        prior_path=prior, planned_path=[(50.0, 50.0, 100.0), (30.0, 25.0, 80.0)],
        views=[ViewMsg(view_id=i, position_enu=p, flown=i < 2) for i, p in enumerate(prior)],
        hulls=[HullMsg(id="change_001", vertices=box.vertices.tolist(), faces=box.faces.tolist(), volume_m3=7500.0,
                       centroid_enu=(30, 25, 25))],
        target=HullMsg(id="change_001", vertices=box.vertices.tolist()),
        timings={"prior_planning": 1.9, "nbv_step": 0.031, "perception_frame": 0.42},
        decisions=["view 3: change detected near (30, 25)", "next best view 7 chosen"])

    def publish_latest() -> None:
        """What a controller keeps publishing: the site, its planner state, the latest frame."""
        ctrl.publish_site(site)
        ctrl.publish_planner_state(state)
        ctrl.publish_frame(_frame(3, 17))
        ctrl.publish_perception(3, 17, t1_render=_frame(3, 17).image(), diff_mask=np.eye(96, 128, dtype=bool),
                                stats={"inliers": 212, "changed_share": 0.04})

    ready_js = """(() => {
        const pts = (id) => (document.querySelector(id)?.getAttribute('points') || '').split(' ').filter(Boolean).length;
        return pts('#prior-path') === 4 && pts('#flown-path') >= 6
            && !!document.querySelector("#layer-hulls polygon.hull[data-id='change_001']")
            && document.querySelector('#img-mask').naturalWidth === 128
            && document.querySelector('#img-frame').naturalWidth === 128
            && document.querySelectorAll('#layer-footprints polygon').length === 2
            && !!document.querySelector('#events li'); })()"""
    # zenoh drops puts under congestion and a new subscription takes a moment to be routed:
    # publish as a controller does (a lossy telemetry stream, the latest state again and
    # again) until the page shows all of it
    deadline = time.time() + 30.0
    k = 0
    ready = False
    while time.time() < deadline and not ready:
        if k % 5 == 0:
            publish_latest()
            ctrl.publish_event("capture view 3 ok", kind="capture")
        ctrl.publish_telemetry(state="flying", armed=True, in_air=True, position_enu=(-50.0 + 20 * k, -50.0, 100.0),
                               heading_deg=90.0, battery_pct=76.0, gnss_fix="3d", gnss_sats=14, link_quality=0.97,
                               mission_index=k, mission_count=12)
        k += 1
        time.sleep(0.2)
        ready = page.evaluate(ready_js)
    assert ready, "the page did not show the published site, plan, hull, frame and flown path"
    assert page.locator("#layer-footprints polygon").count() == 2
    assert page.locator("#site-image").get_attribute("href").startswith("data:image/png;base64,")
    assert page.locator("#vehicle").get_attribute("visibility") == "visible"
    assert "rotate(90)" in page.locator("#vehicle").get_attribute("transform")
    assert page.locator("#st-battery").inner_text().startswith("76")
    assert page.locator("#st-state").inner_text() == "flying"
    assert "3d" in page.locator("#st-gnss").inner_text()
    assert page.locator("#frame-caption").inner_text() == "view 3 · seq 17"
    assert page.evaluate("document.querySelector('#img-frame').naturalWidth") == 128
    assert "nbv_step" in page.locator("#timings").inner_text()
    assert "next best view 7" in page.locator("#decisions").inner_text()
    page.wait_for_selector("#events li:has-text('capture view 3 ok')", timeout=5000)
    # the hull's 2D outline is the box footprint (ENU x, -y in svg coordinates)
    ring = [tuple(map(float, p.split(","))) for p in page.locator("polygon.hull").get_attribute("points").split()]
    assert sorted(ring) == sorted([(22.5, -20.0), (37.5, -20.0), (37.5, -30.0), (22.5, -30.0)])

    # pause: a confirmation first; cancelling sends nothing
    page.click("button[data-cmd='pause']")
    page.wait_for_selector("#confirm[open]", timeout=5000)
    assert "holds its position" in page.locator("#confirm-text").inner_text()
    page.click("#confirm-cancel")
    time.sleep(0.5)
    assert received == []
    page.click("button[data-cmd='pause']")
    page.click("#confirm-ok")
    page.wait_for_selector("#ack.ok:has-text('pause: accepted')", timeout=10000)
    assert [c.command for c in received] == ["pause"] and received[0].source == "console"
    assert "state paused" in page.locator("#ack").inner_text()
    page.wait_for_selector("#events li:has-text('operator command: pause')", timeout=5000)
    assert page.locator("#bus-state").inner_text() == "bus connected"
    shot = tmp_path / "console_live.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 10000
    assert errors == []
    page.close()


@pytest.mark.browser
def test_result_folder_opens_in_the_page(browser, tmp_path: Path):
    geo = Geo(60.1699, 24.9384, 12.0)
    out = tmp_path / "out"
    j = Journal(out)
    box = _box_vertices(-20, 10, 12, 12, 30)
    recs = j.write_hulls([(box.vertices, box.faces)], geo)
    j.write_path(np.array([[0, 0, 20], [-40, 0, 100], [-40, 40, 100], [0, 40, 100]], float), geo)
    img = np.full((48, 64, 3), 120, np.uint8)
    j.write_frame(1, 1, encode_jpeg(img), {"pose": {"position_enu": [-40, 0, 100], "heading_deg": 0}, "inliers": 99},
                  diff_mask=np.ones((48, 64), bool), t1_render=img)
    j.record("decision", message="target change_001 explored")
    j.write_json("site.json", SiteInfo(name="tiny", origin={"lat": geo.lat, "lon": geo.lon, "alt": geo.alt},
                                       bounds_enu=(-60, -60, 60, 60), footprints=[[(-26, 4), (-14, 4), (-14, 16)]]))
    j.write_summary({"scene": "tiny", "views_flown": 5, "path_length_m": 160.0, "flight_time_s": 40.0, "prior_views": 4,
                     "changes": [r.summary_entry() for r in recs],
                     "timing_s": {"prior_planning": 0.5, "nbv_step_mean": 0.02, "perception_frame_mean": 0.3}})
    j.close()
    cfg = RevisitConfig(console=ConsoleConfig(port=free_tcp_port()))
    st = ServerThread(ConsoleServer(cfg, result=out))
    url = st.start()
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        page.wait_for_selector("#layer-hulls polygon.hull[data-id='change_001']", state="attached", timeout=10000)
        assert page.locator("#commands").is_hidden()
        assert page.locator("#layer-footprints polygon").count() == 1  # site.json of the folder
        assert "views flown5" in page.locator("#summary").inner_text().replace("\t", "").replace("\n", "")
        pts = page.locator("#flown-path").get_attribute("points").split()
        assert len(pts) == 4
        x, y = map(float, pts[2].split(","))
        assert (x, y) == pytest.approx((-40.0, -40.0), abs=0.05)  # WGS84 path back in ENU
        page.wait_for_function("document.querySelector('#img-mask').naturalWidth === 64", timeout=10000)
        assert "target change_001 explored" in page.locator("#decisions").inner_text()
        page.screenshot(path=str(tmp_path / "console_result.png"))
        page.close()
    finally:
        st.stop()


def test_bind_rules_and_token(tmp_path: Path):
    with pytest.raises(ConsoleError, match="console.token"):
        ConsoleServer(RevisitConfig(console=ConsoleConfig(host="0.0.0.0")))
    with pytest.raises(ConsoleError, match="not loopback"):
        check_bind("192.168.1.20", None)
    check_bind("0.0.0.0", "tok")  # with a token it may serve the field network
    check_bind("::1", None)
    check_bind("localhost", None)

    async def scenario() -> None:
        import aiohttp

        port = free_tcp_port()
        ctrl = Bus(loopback_config(port, listen=True))
        got: list[Command] = []
        ctrl.on_command(lambda c: (got.append(c), CommandAck(id=c.id, command=c.command, accepted=True))[1])
        ctrl.publish_site(SiteInfo(name="early", bounds_enu=(0, 0, 10, 10)))  # before the console exists
        cfg = RevisitConfig(bus=loopback_config(port, listen=False),
                            console=ConsoleConfig(port=free_tcp_port(), token="s3cret"))
        server = ConsoleServer(cfg)
        url = await server.start()
        for _ in range(100):
            if ctrl.session.info.peers_zid():
                break
            await asyncio.sleep(0.02)
        try:
            async with aiohttp.ClientSession() as http:
                info = await (await http.get(url + "api/info")).json()
                assert info["token_required"] is True
                for _ in range(100):  # a late console reads the latched site
                    state = await (await http.get(url + "api/state")).json()
                    if state["site"]:
                        break
                    await asyncio.sleep(0.05)
                assert state["site"]["name"] == "early"
                r = await http.post(url + "api/command", json={"command": "abort"})
                assert r.status == 403
                r = await http.post(url + "api/command", json={"command": "abort"}, headers={"X-Revisit-Token": "wrong"})
                assert r.status == 403
                r = await http.post(url + "api/command", json={"command": "fly-away"}, headers={"X-Revisit-Token": "s3cret"})
                assert r.status == 400
                assert got == []
                r = await http.post(url + "api/command", json={"command": "abort"}, headers={"X-Revisit-Token": "s3cret"})
                body = await r.json()
                assert r.status == 200 and body["ack"]["accepted"] is True and body["ack"]["command"] == "abort"
                assert [c.command for c in got] == ["abort"] and got[0].token == "s3cret"
                r = await http.get(url + "static/../server.py")
                assert r.status == 404
        finally:
            await server.stop()
            ctrl.close()

    # its own thread: Playwright's sync API may hold this thread's event loop
    errors: list[BaseException] = []
    t = threading.Thread(target=lambda: _capture(errors, lambda: asyncio.run(scenario())))
    t.start()
    t.join(60)
    assert not t.is_alive(), "token scenario hung"
    if errors:
        raise errors[0]


def _capture(errors: list, fn) -> None:
    try:
        fn()
    except BaseException as exc:
        errors.append(exc)


def test_site_from_bundle_top_view(box_bundle: Path):
    from mission.console.server import site_from_bundle

    site = site_from_bundle(box_bundle, image_px=128)
    assert site.bounds_enu == pytest.approx((-60, -60, 60, 60))
    assert site.origin["lat"] == pytest.approx(60.1699)
    assert len(site.footprints) == 2  # the two buildings, not the ground
    boxes = sorted(np.r_[np.min(fp, axis=0), np.max(fp, axis=0)].round(1).tolist() for fp in site.footprints)
    assert boxes == [[-10.0, -10.0, 10.0, 10.0], [22.5, 20.0, 37.5, 30.0]]
    import base64

    from mission.bus import decode_jpeg

    img = decode_jpeg(base64.b64decode(site.image_png_b64))
    assert img.shape == (128, 128, 3)
    # the tall box (30, 25) is brighter (height shading) than the ground around it
    row, col = int((60 - 25) / 120 * 128), int((30 + 60) / 120 * 128)
    assert img[row, col].mean() > img[5, 5].mean()


def test_cli_console_bad_result_folder(tmp_path: Path):
    from typer.testing import CliRunner

    from mission.cli import app

    r = CliRunner().invoke(app, ["console", "--result", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "no such result folder" in " ".join(r.output.split())


def test_console_started_before_the_controller_catches_up():
    """The console comes up first; the controller appears later and publishes its site and
    plan before the peers have connected: the console still shows them (latched values)."""
    port = free_tcp_port()
    cfg = RevisitConfig(bus=loopback_config(port, listen=True), console=ConsoleConfig(port=free_tcp_port()))
    st = ServerThread(ConsoleServer(cfg))  # joins tcp/127.0.0.1:<port>, nobody there yet
    url = st.start()
    ctrl = Bus(loopback_config(port, listen=True))
    try:
        ctrl.publish_site(SiteInfo(name="late", bounds_enu=(0, 0, 50, 50)))
        ctrl.publish_planner_state(PlannerState(prior_path=[(0, 0, 90), (50, 50, 90)]))
        import json
        import urllib.request

        deadline = time.time() + 15
        state = {}
        while time.time() < deadline:
            state = json.loads(urllib.request.urlopen(url + "api/state", timeout=5).read())
            if state["site"] and state["planner"] and state["bus_connected"]:
                break
            time.sleep(0.2)
        assert state["bus_connected"] is True
        assert state["site"]["name"] == "late" and state["planner"]["prior_path"][1] == [50, 50, 90]
    finally:
        st.stop()
        ctrl.close()
