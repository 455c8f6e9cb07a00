"""``revisit fly`` end to end on loopback: sitl-lite (real MAVLink over UDP) + the camera
node (sim back end, Zenoh) + the controller, on a tiny textured scene with a 320 px camera
and the emulator at x30. Every flight ends landed and disarmed with its result folder
complete; the faults (lost frame, rejected and partial uploads, a 10 % lossy link, a
link drop, low battery, an operator abort, a ground-station kill + --resume) each end in
a safe state with nothing lost and only verified missions flown. The operator at a
terminal (a pty): the take-off question, and Ctrl-C (pause, ask, continue or abort).
The demo scene: tests/test_fly_demo_e2e.py."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission.flight_state import planner_states
from test_fly_e2e_support import (accepted_missions, check_result_folder, count_kind, harness, records, summary, tiny_config,
                                  tiny_scene, when)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("fly")
    return tiny_scene(d / "scene"), tiny_config(d / "cfg.yaml")


def _opts(**kw):
    from mission.controller import FlyOptions

    return FlyOptions(**kw)


async def test_fly_tiny_scene_like_the_rehearsal(tiny, tmp_path):
    """The same planner / perception wiring as ``revisit rehearse``: the same stops in the
    same order, the same changes, waypoints replaced in flight."""
    from mission.controller import fly_async
    from mission.rehearsal import run_rehearsal

    scene, cfg_path = tiny
    n = 18                                  # the change is found near stop 11, then explored
    async with harness(scene, cfg_path) as h:
        out = tmp_path / "flight"
        # a one-stop lookahead: the segment is refilled in flight every other stop
        s = await fly_async(scene, h.cfg, out, yes=True, options=_opts(max_stops=n, lookahead_stops=1), quiet=True)
        check_result_folder(out, h.sim)
    assert s["stops_flown"] == n and s["uploads"]["in_flight"] >= 1
    flown = [(r["planned"]["stop"], r["planned"]["mode"]) for r in records(out, "view")]
    ups = records(out, "upload")
    assert sum(1 for u in ups if u["in_flight"]) == s["uploads"]["in_flight"]
    decisions = records(out, "decision")
    assert any(d["upload"] and d["moving"] for d in decisions)       # replaced while flying to a stop
    assert any(d["upload"] and not d["moving"] for d in decisions)   # replaced while holding at one
    # every capture happened at the planned stop, with the vehicle holding there
    for c in records(out, "capture"):
        stop = next(r for r in records(out, "view") if r["stop"] == c["stop"])
        assert np.linalg.norm(np.asarray(c["pose_enu"]) - np.asarray(stop["position_enu"])) < 1.2
    reh = run_rehearsal(scene, cfg_path, tmp_path / "rehearsal", max_stops=n, quiet=True, report=False)
    planned = [(r["planned"]["stop"], r["planned"]["mode"]) for r in records(tmp_path / "rehearsal", "view")]
    # identical decisions until perception sees the change: the frames agree to ~1 grey
    # level (the autopilot reports the pose to a few mm), and change detection is not
    # smooth in its input, so from there the two may explore with different views ...
    first = min(i for i, r in enumerate(records(tmp_path / "rehearsal", "view")) if r["target"] is not None)
    assert flown[:first] == planned[:first] and first >= 5
    # ... but they find the same changes: the same ground-truth changes detected (volume
    # IoU, mission.evaluate), and every building-sized hull (>= 1000 m^3; smaller clusters
    # come and go with the noise) of either lies on the added building (x 25..55, y 18..42)
    from mission.evaluate import evaluate_result

    ev_f = evaluate_result(out, scene, iou_min=0.05)
    ev_r = evaluate_result(tmp_path / "rehearsal", scene, iou_min=0.05)
    assert {m.gt_id for m in ev_f.matches} == {m.gt_id for m in ev_r.matches} == {"c01"}
    for c in [c for c in s["changes"] + reh["changes"] if c["volume_m3"] >= 1000.0]:
        assert 20.0 < c["centroid_enu"][0] < 60.0 and 13.0 < c["centroid_enu"][1] < 47.0, c
    # the flight's tracker handed the planner a target (whether its first explore stop falls
    # inside these 18 stops depends on when a second frame confirms the area)
    assert any(r.get("target") is not None for r in records(out, "view"))
    # the flight folder replays to the flight's own hulls (revisit replay; the scene and
    # config are the ones the flight's log and config.resolved.yaml name)
    from mission.replay import run_replay

    rep = run_replay(out, tmp_path / "replay", quiet=True, report=False)
    assert rep["replay"]["frames"] == s["views_flown"] and s["changes"]
    assert sorted(c["volume_m3"] for c in rep["changes"]) == pytest.approx(sorted(c["volume_m3"] for c in s["changes"]), rel=1e-6)


async def test_lost_frame_rejected_partial_uploads_and_a_lossy_link(tiny, tmp_path):
    from mission.controller import fly_async

    scene, cfg_path = tiny
    out = tmp_path / "faults"
    async with harness(scene, cfg_path) as h:
        lossy = {}

        async def faults():
            await when(lambda: count_kind(out, "view") >= 1)
            h.node.drop_next(1)                      # the next capture request is lost
            h.sim.reject_uploads(2)                  # the next two uploads: MISSION_ACK DENIED
            await when(lambda: count_kind(out, "upload_failed") >= 2)
            h.sim.reject_uploads(1, result=1, after_items=2)   # then one fails half way
            await when(lambda: h.sim.state().uploads_rejected >= 3)
            h.sim.set_loss(0.10)                     # 10 % of MAVLink messages lost, both ways
            lossy["from"] = count_kind(out, "upload")
            await when(lambda: count_kind(out, "view") >= 5, 90)
            lossy["to"] = count_kind(out, "upload")
            h.sim.set_loss(0.0)

        task = asyncio.create_task(faults())
        s = await fly_async(scene, h.cfg, out, yes=True, options=_opts(max_stops=6, lookahead_stops=1), quiet=True)
        await asyncio.wait_for(task, 5)
        check_result_folder(out, h.sim)
        assert h.sim.state().uploads_rejected == 3
    fails = records(out, "upload_failed")
    assert [f["reason"] for f in fails] == ["rejected", "rejected"]   # the partial one was retried inside the adapter
    assert lossy["to"] - lossy["from"] >= 2                           # in-flight uploads over the lossy link
    retried = [c for c in records(out, "capture") if c["attempt"] > 0]
    assert retried and retried[0]["received"] == retried[0]["requested"]
    assert s["views_skipped"] == 0 and s["stops_flown"] == 6
    assert not records(out, "upload_abandoned")


async def test_link_drop_mid_mission_keeps_state_and_continues(tiny, tmp_path):
    from mission.controller import fly_async

    scene, cfg_path = tiny
    out = tmp_path / "link"
    async with harness(scene, cfg_path) as h:
        async def drop():
            await when(lambda: count_kind(out, "view") >= 2)
            h.sim.drop_link(5.0)

        task = asyncio.create_task(drop())
        s = await fly_async(scene, h.cfg, out, yes=True, options=_opts(max_stops=5), quiet=True)
        await task
        check_result_folder(out, h.sim)
    kinds = [r["kind"] for r in records(out)]
    assert "link_lost" in kinds and "link_regained" in kinds
    assert kinds.index("link_lost") < kinds.index("link_regained")
    assert s["stops_flown"] == 5 and s["views_skipped"] == 0


async def test_low_battery_returns_after_the_view_then_resumes_after_a_swap(tiny, tmp_path):
    from mission.controller import fly_async

    scene, cfg_path = tiny
    out = tmp_path / "battery"
    async with harness(scene, cfg_path) as h:
        async def drain():
            await when(lambda: count_kind(out, "view") >= 2)
            h.sim.set_battery(25.3)                 # below the reserve (25 %) + the way home

        task = asyncio.create_task(drain())
        s = await fly_async(scene, h.cfg, out, yes=True, quiet=True)
        await task
        check_result_folder(out, h.sim)
        kinds = [r["kind"] for r in records(out)]
        assert "battery_return" in kinds and "rtl" in kinds and "landed" in kinds
        assert s["end_reason"].startswith("battery")
        assert 3 <= s["stops_flown"] <= 4               # the view under way was finished, then home
        # battery swap, then --resume: armed and airborne again, on from the journalled decision
        from mission.controller import MissionController
        from planning.scene import load_bundle

        decision = records(out, "planner_state")[-1]["decision"]
        h.sim.set_battery(100.0)
        before = s["stops_flown"]
        ctl = MissionController(h.cfg, load_bundle(scene, with_t2=False), scene, out, resume=True, yes=True,
                                options=_opts(max_stops=before + 2), quiet=True)
        s2 = await ctl.run()
        check_result_folder(out, h.sim)
    assert s2["stops_flown"] == before + 2 and s2["end_reason"] == "stop limit"
    kinds = [r["kind"] for r in records(out)]
    assert kinds.count("takeoff") == 2 and kinds.count("landed") == 2 and "resume" in kinds
    assert records(out, "view")[before]["planned"]["stop"] == decision["stop"]


async def test_operator_pause_resume_and_abort_over_zenoh(tiny, tmp_path):
    from mission.controller import fly_async

    scene, cfg_path = tiny
    out = tmp_path / "operator"
    async with harness(scene, cfg_path) as h:
        acks = []

        async def console():
            await when(lambda: count_kind(out, "view") >= 1)
            with h.console_bus() as b:
                await b.wait_connected(5)
                _, ack = await b.command("pause", timeout=5)
                acks.append(ack)
                await when(lambda: h.sim.state().mode == "HOLD", 10)
                held = h.sim.state()
                await asyncio.sleep(0.3)
                assert np.hypot(h.sim.state().north_m - held.north_m, h.sim.state().east_m - held.east_m) < 1.0
                _, ack = await b.command("resume", timeout=5)
                acks.append(ack)
                await when(lambda: count_kind(out, "view") >= 3, 30)
                _, ack = await b.command("abort", timeout=5)
                acks.append(ack)

        task = asyncio.create_task(console())
        s = await fly_async(scene, h.cfg, out, yes=True, quiet=True)
        await task
        check_result_folder(out, h.sim)
    assert [a.accepted for a in acks] == [True, True, True] and acks[0].state == "paused"
    assert s["end_reason"].startswith("operator abort")
    assert [r["command"] for r in records(out, "command")] == ["pause", "resume", "abort"]


async def test_ground_station_kill_then_resume_restores_the_planner(tiny, tmp_path):
    """``revisit fly`` in its own process, killed (SIGKILL) mid-flight; the vehicle holds at
    its stop; ``revisit fly --resume`` restores planner, tracker and counters from the log
    and flies on from the journalled decision."""
    from mission.controller import FlyOptions, MissionController
    from mission.config import load_config
    from planning.scene import load_bundle

    scene, cfg_path = tiny
    out = tmp_path / "killed"
    async with harness(scene, cfg_path) as h:
        cfg_file = h.write_config(tmp_path / "flight.yaml")
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        proc = subprocess.Popen([sys.executable, "-m", "mission.cli", "fly", str(scene), "--config", str(cfg_file),
                                 "--out", str(out), "--yes"], cwd=str(ROOT), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            await when(lambda: count_kind(out, "planner_state") >= 3 or proc.poll() is not None, 120)
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stderr.close()
        before = records(out)
        last_state = planner_states(before)[-1]
        views_before = [r for r in before if r["kind"] == "view"]
        await asyncio.sleep(0.5)
        st = h.sim.state()
        assert st.armed and not st.landed and st.mode == "MISSION"     # hovering on the plan, not lost
        cfg = load_config(out / "config.resolved.yaml")
        ctl = MissionController(cfg, load_bundle(scene, with_t2=False), scene, out, resume=True, yes=True,
                                options=FlyOptions(max_stops=len(views_before) + 3), quiet=True)
        s = await ctl.run()
        check_result_folder(out, h.sim)
    after = records(out)
    res = next(r for r in after if r["kind"] == "resume")
    assert res["visited"] == len(last_state["planner"]["visited"]) and res["decision"] == last_state["decision"]
    views_after = [r for r in after if r["kind"] == "view"][len(views_before):]
    assert views_after and views_after[0]["stop"] == last_state["decision"]["stop"]
    stops = [r["stop"] for r in after if r["kind"] == "view"]
    assert len(stops) == len(set(stops))            # nothing flown twice, nothing forgotten
    assert s["stops_flown"] == len(views_before) + 3 == len(stops)
    ids = [r["view_id"] for r in after if r["kind"] == "frame"]
    assert len(ids) == len(set(ids))
    assert any(r["kind"] == "perception_warmed" and r["frames"] > 0 for r in after)


async def test_gimbal_rig_flies_gimbal_items_and_headings(tiny, tmp_path):
    """One camera on a gimbal: each view is its own stop; the segment points the gimbal
    (DO_GIMBAL_MANAGER_PITCHYAW) before the leg and turns the vehicle to the heading."""
    import yaml

    from mission.controller import fly_async
    from mission.mission_items import DO_GIMBAL_MANAGER_PITCHYAW

    scene, cfg_path = tiny
    c = yaml.safe_load(cfg_path.read_text())
    c["rig"]["kind"] = "gimbal"
    gcfg = tmp_path / "gimbal.yaml"
    gcfg.write_text(yaml.safe_dump(c))
    out = tmp_path / "gimbal"
    async with harness(scene, gcfg) as h:
        pitches = []

        async def watch():
            while True:
                pitches.append(round(h.sim.state().gimbal_pitch_deg, 1))
                await asyncio.sleep(0.05)

        task = asyncio.create_task(watch())
        s = await fly_async(scene, h.cfg, out, yes=True, options=_opts(max_stops=5), quiet=True)
        task.cancel()
        check_result_folder(out, h.sim)
        held = h.sim.mission()
    assert s["rig"] == "gimbal" and s["views_flown"] == 5            # one view per stop
    assert any(it.command == DO_GIMBAL_MANAGER_PITCHYAW for it in held)
    views = records(out, "view")
    tilts = {v["planned"]["orientations"][0] for v in views}
    assert all(len(v["planned"]["orientations"]) == 1 for v in views)
    if tilts - {"nadir"}:
        assert -60.0 in pitches                                        # tilt 30 deg -> pitch -60 deg
    for cap in records(out, "capture"):
        v = next(v for v in views if v["stop"] == cap["stop"])
        fr = next(r for r in records(out, "frame") if r["seq"] == cap["seq"])
        meta = json.loads((out / fr["meta"]).read_text())
        if v["planned"]["orientations"][0] != "nadir":               # the camera looks where the view looks
            assert abs(((meta["pose_at_exposure"]["heading_deg"] - cap["yaw_deg"]) + 180) % 360 - 180) < 5.0


def _spawn_fly(scene: Path, cfg_file: Path, out: Path, stdin, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
               yes: bool = True):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "mission.cli", "fly", str(scene), "--config", str(cfg_file),
                             "--out", str(out)] + (["--yes"] if yes else []), cwd=str(ROOT), env=env, stdin=stdin,
                            stdout=stdout, stderr=stderr)


class _Terminal:
    """A pty as the process's terminal; ``text`` is everything it wrote there."""

    def __init__(self) -> None:
        import pty

        self.master, self.slave = pty.openpty()
        self.buf = bytearray()
        self.loop = asyncio.get_running_loop()
        self.loop.add_reader(self.master, self._drain)

    def _drain(self) -> None:
        try:
            self.buf.extend(os.read(self.master, 65536))
        except OSError:                       # the process closed the terminal
            self.loop.remove_reader(self.master)

    def spawned(self) -> None:
        os.close(self.slave)

    def type(self, text: str) -> None:
        os.write(self.master, text.encode())

    def count(self, needle: bytes) -> int:
        return self.buf.count(needle)

    @property
    def text(self) -> str:
        return self.buf.decode(errors="replace")

    def close(self) -> None:
        self.loop.remove_reader(self.master)
        os.close(self.master)


@contextlib.contextmanager
def _fly_at_terminal(scene: Path, cfg_file: Path, out: Path, yes: bool = True):
    """``revisit fly`` with a pty as its terminal: yields ``(terminal, process)``; the
    process is killed if still running and the terminal closed on the way out."""
    term = _Terminal()
    proc = _spawn_fly(scene, cfg_file, out, stdin=term.slave, stdout=term.slave, stderr=term.slave, yes=yes)
    term.spawned()
    try:
        yield term, proc
    finally:
        if proc.poll() is None:
            proc.kill()
        term.close()


async def _wait_exit(proc, timeout: float = 120.0) -> int:
    await when(lambda: proc.poll() is not None, timeout)
    return proc.returncode


async def test_take_off_is_confirmed_at_the_terminal_and_a_no_flies_nothing(tiny, tmp_path):
    """Without ``--yes`` the operator reads the feasibility report and answers at the
    terminal; 'n' ends the run before anything is uploaded or armed."""
    scene, cfg_path = tiny
    out = tmp_path / "declined"
    async with harness(scene, cfg_path) as h:
        with _fly_at_terminal(scene, h.write_config(tmp_path / "flight.yaml"), out, yes=False) as (term, proc):
            await when(lambda: term.count(b"Take off and fly this mission? [y/N]") == 1 or proc.poll() is not None, 120)
            assert proc.poll() is None, term.text[-2000:]
            assert "feasibility" in term.text.lower() or (out / "feasibility.txt").is_file()
            term.type("n\n")
            assert await _wait_exit(proc) == 2, term.text[-2000:]
        assert "take-off declined" in term.text
        st = h.sim.state()
        assert not st.armed and st.landed and st.mission_count == 0 and accepted_missions(h.sim) == 0
    assert records(out, "end")[-1]["reason"] == "operator declined take-off"
    assert (out / "feasibility.txt").is_file() and (out / "feasibility.png").is_file()


async def test_ctrl_c_at_a_terminal_pauses_asks_then_continues_or_aborts(tiny, tmp_path):
    """``revisit fly`` at a terminal (a pty): Ctrl-C holds the vehicle and asks; 'c' flies
    on, a second Ctrl-C and 'a' return and land with the results written."""
    scene, cfg_path = tiny
    out = tmp_path / "ctrl_c"
    async with harness(scene, cfg_path) as h:
        with _fly_at_terminal(scene, h.write_config(tmp_path / "flight.yaml"), out) as (term, proc):
            asked = lambda: term.count(b"[c]ontinue or [a]bort")   # noqa: E731
            await when(lambda: count_kind(out, "view") >= 1 or proc.poll() is not None, 120)
            assert proc.poll() is None, term.text[-2000:]
            proc.send_signal(signal.SIGINT)
            await when(lambda: asked() == 1, 30)
            assert "paused: [c]ontinue" in term.text
            await when(lambda: h.sim.state().mode == "HOLD", 10)
            views = count_kind(out, "view")
            await asyncio.sleep(1.0)               # held: no stop is flown while the operator thinks
            assert count_kind(out, "view") <= views + 1
            term.type("c\n")
            await when(lambda: h.sim.state().mode == "MISSION", 10)
            await when(lambda: count_kind(out, "view") >= views + 2, 60)
            proc.send_signal(signal.SIGINT)
            await when(lambda: asked() == 2, 30)
            term.type("a\n")
            assert await _wait_exit(proc) == 0, term.text[-2000:]
        check_result_folder(out, h.sim)
    cmds = [(r["command"], r["source"]) for r in records(out, "command")]
    assert cmds == [("pause", "ctrl-c"), ("resume", "ctrl-c"), ("pause", "ctrl-c"), ("abort", "ctrl-c")]
    assert summary(out)["end_reason"] == "operator abort (ctrl-c)"
    kinds = [r["kind"] for r in records(out)]
    assert kinds.index("rtl") < kinds.index("landed") < kinds.index("end")


async def test_ctrl_c_without_a_terminal_returns_and_lands_at_once(tiny, tmp_path):
    scene, cfg_path = tiny
    out = tmp_path / "ctrl_c_batch"
    async with harness(scene, cfg_path) as h:
        proc = _spawn_fly(scene, h.write_config(tmp_path / "flight.yaml"), out, stdin=subprocess.DEVNULL)
        try:
            await when(lambda: count_kind(out, "view") >= 1 or proc.poll() is not None, 120)
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            proc.send_signal(signal.SIGINT)
            assert await _wait_exit(proc) == 0, proc.stderr.read().decode()[-2000:]
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stderr.close()
        check_result_folder(out, h.sim)
    s = summary(out)
    assert s["end_reason"] == "Ctrl-C" and s["status"] == "complete"
    assert [r["interactive"] for r in records(out, "ctrl_c")] == [False]
    assert not records(out, "command")
