"""The ground-station operator console (issue 7): a web page fed by the controller's Zenoh
topics (``mission.bus``), or by a finished result folder (``mission.journal``).

Live: subscribes ``telemetry``, ``planner/state``, ``site``, ``camera/frames``,
``perception/render``, ``perception/mask``, ``events``, ``command/ack`` and pushes them to
every browser over a websocket (``/ws``); the page posts operator commands to
``/api/command``, which publishes a ``mission.bus.Command`` on ``command`` and waits for
its ``command/ack``. Every command is logged (python logging and the page's log).

Security: binds 127.0.0.1 by default. Bound to any other address the console refuses to
start without ``console.token``; when a token is set, every command must carry it
(``X-Revisit-Token`` header or the ``token`` field), and it travels in the command so the
controller can check it too.
"""

from __future__ import annotations

import asyncio
import base64
import hmac
import ipaddress
import json
import logging
import signal
import time
from collections import deque
from pathlib import Path
from typing import Any

from mission.config import RevisitConfig, load_config
from mission.errors import RevisitError

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
MAX_FLOWN = 20000
MAX_EVENTS = 500
ACK_TIMEOUT_S = 5.0


class ConsoleError(RevisitError):
    """The console cannot start (unsafe bind, bad result folder, port in use)."""


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Refuse a non-loopback bind without an access token."""
    if not is_loopback(host) and not token:
        raise ConsoleError(f"console.host is {host!r} (not loopback): set console.token so that only the "
                           "operator can command the vehicle, or bind 127.0.0.1")


# --------------------------------------------------------------------------- state


class ConsoleState:
    """What the page shows, as JSON-ready dicts (ENU metres throughout)."""

    def __init__(self) -> None:
        self.mode = "live"
        self.site: dict | None = None
        self.planner: dict | None = None
        self.telemetry: dict | None = None
        self.flown: list[list[float]] = []
        self.frame: dict | None = None
        self.images: dict[str, tuple[bytes, str]] = {}  # frame | render | mask -> (bytes, mime)
        self.image_meta: dict[str, dict] = {}
        self.image_version: dict[str, int] = {"frame": 0, "render": 0, "mask": 0}
        self.events: deque[dict] = deque(maxlen=MAX_EVENTS)
        self.acks: deque[dict] = deque(maxlen=50)
        self.result: dict | None = None
        self.bus_connected = False

    def add_position(self, p) -> bool:
        if p is None:
            return False
        p = [round(float(c), 2) for c in p]
        if self.flown:
            last = self.flown[-1]
            if sum((a - b) ** 2 for a, b in zip(p, last)) < 0.25:
                return False
        self.flown.append(p)
        if len(self.flown) > MAX_FLOWN:
            del self.flown[: len(self.flown) - MAX_FLOWN]
        return True

    def snapshot(self) -> dict[str, Any]:
        return {"mode": self.mode, "site": self.site, "planner": self.planner, "telemetry": self.telemetry,
                "flown": self.flown, "images": {k: {"v": v, **self.image_meta.get(k, {})} for k, v in self.image_version.items()},
                "frame": self.frame, "bus_connected": self.bus_connected, "events": list(self.events), "acks": list(self.acks), "result": self.result}


# --------------------------------------------------------------------------- result folder


def load_result_state(out_dir: Path) -> dict[str, Any]:
    """A result folder as the page's state: hulls (from the PLYs), path (ENU), frames, log."""
    import numpy as np
    import trimesh

    from mission.journal import JournalError, read_result
    from planning.scene import Geo

    out = Path(out_dir)
    try:
        res = read_result(out)
    except JournalError as exc:
        raise ConsoleError(str(exc)) from None
    summary = res["summary"] or {}
    origin = summary.get("origin")
    path_fc = res["path"] or {"features": []}
    if origin is None:
        for f in path_fc.get("features", []):
            origin = (f.get("properties") or {}).get("origin") or origin
    if origin is None and res["site"]:
        origin = res["site"].get("origin")
    coords_all = [c for f in path_fc.get("features", []) for c in f["geometry"]["coordinates"]]
    if origin is None and coords_all:
        origin = {"lon": coords_all[0][0], "lat": coords_all[0][1], "alt": 0.0}
    flown: list[list[list[float]]] = []
    if origin is not None:
        geo = Geo(float(origin["lat"]), float(origin["lon"]), float(origin.get("alt", 0.0)))
        for f in path_fc.get("features", []):
            c = np.asarray(f["geometry"]["coordinates"], dtype=float)
            if c.ndim == 2 and len(c):
                alt = c[:, 2] if c.shape[1] > 2 else np.zeros(len(c))
                enu = geo.geodetic2enu(np.column_stack([c[:, 1], c[:, 0], alt]))
                flown.append(np.round(enu, 2).tolist())
    hulls = []
    for ch in summary.get("changes", []):
        p = out / ch.get("hull", "")
        if not p.is_file():
            continue
        m = trimesh.load(p, force="mesh")
        hulls.append({"id": ch.get("id"), "vertices": np.round(m.vertices, 2).tolist(), "faces": m.faces.tolist(),
                      "volume_m3": ch.get("volume_m3"), "centroid_enu": ch.get("centroid_enu")})
    frames = []
    for fr in res["frames"]:
        files = fr.get("files") or {}
        pose = fr.get("pose") or {}
        frames.append({"view_id": fr.get("view_id"), "seq": fr.get("seq"), "files": files,
                       "position_enu": pose.get("position_enu"), "heading_deg": pose.get("heading_deg"),
                       "stats": {k: v for k, v in fr.items() if k not in ("files", "pose", "intrinsics")}})
    decisions = [r for r in res["records"] if r.get("kind") not in ("frame",)][-MAX_EVENTS:]
    pts = [p for seg in flown for p in seg] + [v for h in hulls for v in h["vertices"]]
    site = res["site"]
    if site is None and pts:
        a = np.asarray(pts)
        pad = 20.0
        site = {"name": summary.get("scene", out.name), "origin": origin, "footprints": [],
                "bounds_enu": [float(a[:, 0].min() - pad), float(a[:, 1].min() - pad),
                               float(a[:, 0].max() + pad), float(a[:, 1].max() + pad)]}
    return {"folder": str(out), "summary": res["summary"], "hulls": hulls, "flown": flown, "frames": frames,
            "records": decisions, "site": site}


# --------------------------------------------------------------------------- server


class ConsoleServer:
    """The aiohttp app, its websocket clients and (live mode) the bus subscriptions.

    ``await start()`` binds and subscribes; ``await stop()`` undoes it. ``url`` is the
    page's address once started.
    """

    def __init__(self, config: RevisitConfig | None = None, *, result: Path | None = None, bus=None,
                 host: str | None = None, port: int | None = None) -> None:
        self.config = config or RevisitConfig()
        self.host = host or self.config.console.host
        self.port = self.config.console.port if port is None else port
        self.token = self.config.console.token
        check_bind(self.host, self.token)
        self.result_dir = Path(result) if result is not None else None
        self.state = ConsoleState()
        self._bus = bus
        self._own_bus = bus is None
        self._clients: dict[Any, asyncio.Queue] = {}
        self._runner = None
        self._subs: list = []
        self._watch_task: asyncio.Task | None = None
        self.url: str | None = None

    # -- lifecycle
    async def start(self) -> str:
        from aiohttp import web

        if self.result_dir is not None:
            self.state.mode = "result"
            self.state.result = load_result_state(self.result_dir)
            self.state.site = self.state.result["site"]
        else:
            self._connect_bus()
        app = web.Application(client_max_size=64 * 1024)
        app.add_routes([
            web.get("/", self._index),
            web.get("/static/{name}", self._static),
            web.get("/api/info", self._info),
            web.get("/api/state", self._state),
            web.get("/api/image/{kind}", self._image),
            web.get("/api/result/file", self._result_file),
            web.post("/api/command", self._command),
            web.get("/ws", self._ws),
        ])
        self._runner = web.AppRunner(app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            self._close_bus()
            raise ConsoleError(f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}") from None
        port = site._server.sockets[0].getsockname()[1] if site._server and site._server.sockets else self.port
        self.port = port
        host = self.host if ":" not in self.host else f"[{self.host}]"
        self.url = f"http://{host}:{port}/"
        if self.state.mode == "live":
            self._watch_task = asyncio.get_running_loop().create_task(self._watch_bus())
        return self.url

    async def stop(self) -> None:
        if self._watch_task is not None:
            self._watch_task.cancel()
        for q in list(self._clients.values()):
            q.put_nowait(None)
        for ws in list(self._clients):
            try:
                await ws.close()
            except Exception:
                pass
        self._close_bus()
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    def _connect_bus(self) -> None:
        from mission.bus import Bus, joining_config

        if self._bus is None:
            self._bus = Bus(joining_config(self.config.bus))
        b = self._bus
        self._subs += [
            b.subscribe("telemetry", self._on_telemetry),
            b.subscribe("planner/state", self._on_planner),
            b.subscribe("site", self._on_site),
            b.subscribe("camera/frames", self._on_frame),
            b.subscribe("perception/render", lambda m: self._on_perception("render", m)),
            b.subscribe("perception/mask", lambda m: self._on_perception("mask", m)),
            b.subscribe("events", self._on_event),
            b.subscribe("command/ack", self._on_ack),
        ]

    def _close_bus(self) -> None:
        for s in self._subs:
            s.close()
        self._subs = []
        if self._own_bus and self._bus is not None:
            self._bus.close()
            self._bus = None

    async def _watch_bus(self) -> None:
        """Follow the bus connection (shown on the page); on every (re)connection read the
        latched site, plan and telemetry, so a console started before or after the
        controller, or cut off for a while, catches up."""
        was = None
        while self._bus is not None:
            now = self._bus.connected()
            if now != was:
                self.state.bus_connected = now
                self._push("bus", {"connected": now})
                if now:
                    await self._fetch_latched()
                was = now
            await asyncio.sleep(0.5)

    async def _fetch_latched(self) -> None:
        attr = {"site": "site", "planner/state": "planner", "telemetry": "telemetry"}
        handlers = {"site": self._on_site, "planner/state": self._on_planner, "telemetry": self._on_telemetry}
        for _attempt in range(3):  # the controller's queryables may need a moment to propagate
            missing = [t for t in attr if getattr(self.state, attr[t]) is None]
            if not missing or self._bus is None:
                return
            for topic in missing:
                try:
                    value = await self._bus.fetch_latest(topic, timeout=1.0)
                except Exception as exc:
                    log.debug("no latched %s: %s", topic, exc)
                    continue
                if value is not None and getattr(self.state, attr[topic]) is None:
                    handlers[topic](value)
            await asyncio.sleep(0.3)

    # -- bus -> state -> browsers
    def _push(self, kind: str, data: Any) -> None:
        msg = json.dumps({"type": kind, "data": data})
        for q in self._clients.values():
            if q.qsize() > 400:  # a stalled browser: drop its backlog rather than memory
                while not q.empty():
                    q.get_nowait()
                q.put_nowait(json.dumps({"type": "resync", "data": None}))
            q.put_nowait(msg)

    def _on_telemetry(self, t) -> None:
        self.state.telemetry = t.model_dump(mode="json")
        moved = self.state.add_position(t.position_enu)
        self._push("telemetry", {"telemetry": self.state.telemetry, "point": self.state.flown[-1] if moved else None})

    def _on_planner(self, s) -> None:
        self.state.planner = s.model_dump(mode="json")
        self._push("planner", self.state.planner)

    def _on_site(self, s) -> None:
        self.state.site = s.model_dump(mode="json")
        self._push("site", self.state.site)

    def _on_frame(self, f) -> None:
        self.state.images["frame"] = (f.jpeg, "image/jpeg")
        self.state.image_version["frame"] += 1
        meta = f.meta.model_dump(mode="json")
        self.state.frame = meta
        self.state.image_meta["frame"] = {"view_id": meta["view_id"], "seq": meta["seq"]}
        self._push("image", {"kind": "frame", "v": self.state.image_version["frame"], "meta": meta})

    def _on_perception(self, kind: str, img) -> None:
        self.state.images[kind] = (img.data, "image/jpeg" if kind == "render" else "image/png")
        self.state.image_version[kind] += 1
        meta = img.meta.model_dump(mode="json")
        self.state.image_meta[kind] = meta
        self._push("image", {"kind": kind, "v": self.state.image_version[kind], "meta": meta})

    def _on_event(self, ev) -> None:
        e = ev.model_dump(mode="json")
        self.state.events.append(e)
        self._push("event", e)

    def _on_ack(self, ack) -> None:
        a = ack.model_dump(mode="json")
        self.state.acks.append(a)
        self._push("ack", a)

    def _log_local(self, message: str, level: str = "info", **fields: Any) -> None:
        e = {"t": time.time(), "level": level, "kind": "console", "message": message, "fields": fields}
        getattr(log, "warning" if level == "warning" else "info")(message)
        self.state.events.append(e)
        self._push("event", e)

    # -- http handlers
    async def _index(self, request):
        from aiohttp import web

        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def _static(self, request):
        from aiohttp import web

        name = request.match_info["name"]
        p = (STATIC / name).resolve()
        if p.parent != STATIC or not p.is_file():
            raise web.HTTPNotFound()
        return web.FileResponse(p, headers={"Cache-Control": "no-store"})

    async def _info(self, request):
        from aiohttp import web

        return web.json_response({"mode": self.state.mode, "token_required": bool(self.token),
                                  "vehicle": self.config.bus.vehicle_name, "prefix": self.config.bus.prefix,
                                  "config": self.config.name})

    async def _state(self, request):
        from aiohttp import web

        return web.json_response(self.state.snapshot())

    async def _image(self, request):
        from aiohttp import web

        kind = request.match_info["kind"]
        if kind not in self.state.images:
            raise web.HTTPNotFound()
        data, mime = self.state.images[kind]
        return web.Response(body=data, content_type=mime, headers={"Cache-Control": "no-store"})

    async def _result_file(self, request):
        from aiohttp import web

        if self.result_dir is None:
            raise web.HTTPNotFound()
        rel = request.query.get("path", "")
        root = self.result_dir.resolve()
        p = (root / rel).resolve()
        if root not in p.parents or not p.is_file():
            raise web.HTTPNotFound()
        return web.FileResponse(p)

    async def _command(self, request):
        from aiohttp import web

        from mission.bus import COMMANDS

        if self.state.mode != "live":
            return web.json_response({"error": "a result folder is open: no vehicle to command"}, status=409)
        try:
            body = await request.json()
        except Exception:
            return web.json_response({"error": "expected a JSON body {command, token}"}, status=400)
        if not isinstance(body, dict):
            return web.json_response({"error": "expected a JSON object"}, status=400)
        command = body.get("command")
        if command not in COMMANDS:
            return web.json_response({"error": f"unknown command {command!r}; one of {list(COMMANDS)}"}, status=400)
        given = request.headers.get("X-Revisit-Token") or body.get("token") or ""
        if self.token and not hmac.compare_digest(str(given).encode(), self.token.encode()):
            self._log_local(f"refused {command}: bad or missing access token", level="warning",
                            remote=request.remote)
            return web.json_response({"error": "bad or missing access token"}, status=403)
        self._log_local(f"operator command: {command}", command=command, remote=request.remote)
        cmd, ack = await self._bus.command(command, timeout=ACK_TIMEOUT_S, token=self.token, source="console")
        out = {"command": cmd.model_dump(mode="json", exclude={"token"}), "ack": ack.model_dump(mode="json") if ack else None}
        if ack is None:
            self._log_local(f"{command}: no acknowledgement within {ACK_TIMEOUT_S:.0f} s", level="warning", id=cmd.id)
        else:
            self._log_local(f"{command}: {'accepted' if ack.accepted else 'refused'}"
                            f"{' - ' + ack.message if ack.message else ''}", id=cmd.id, state=ack.state)
        return web.json_response(out)

    async def _ws(self, request):
        from aiohttp import WSMsgType, web

        ws = web.WebSocketResponse(heartbeat=20.0)
        await ws.prepare(request)
        q: asyncio.Queue = asyncio.Queue()
        self._clients[ws] = q
        q.put_nowait(json.dumps({"type": "snapshot", "data": self.state.snapshot()}))

        async def sender() -> None:
            while True:
                msg = await q.get()
                if msg is None or ws.closed:
                    return
                await ws.send_str(msg)

        task = asyncio.get_running_loop().create_task(sender())
        try:
            async for m in ws:
                if m.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.pop(ws, None)
            task.cancel()
        return ws


def site_from_bundle(scene_dir: Path, image_px: int = 768):
    """A ``mission.bus.SiteInfo`` of a scene bundle: building footprints of T1 and a
    top-down colour image (for a controller or rehearsal to publish on ``site``)."""
    import numpy as np

    from mission.bus import SiteInfo, encode_png
    from planning.config import LABEL_ID
    from planning.scene import load_bundle

    b = load_bundle(scene_dir, with_t2=False, with_changes=False)
    m = b.t1
    (xmin, ymin, _), (xmax, ymax, _) = m.bounds
    footprints = []
    from scipy.spatial import ConvexHull
    from scipy.spatial import QhullError

    sel = m.face_labels == LABEL_ID["building"]
    for obj in np.unique(m.face_object[sel]):
        xy = m.vertices[np.unique(m.faces[sel & (m.face_object == obj)])][:, :2]
        if len(xy) < 3:
            continue
        try:
            h = ConvexHull(xy)
        except QhullError:
            continue
        footprints.append([(round(float(x), 2), round(float(y), 2)) for x, y in xy[h.vertices]])
    img = _topdown_image(m, image_px)
    return SiteInfo(name=b.name, origin={"lat": b.geo.lat, "lon": b.geo.lon, "alt": b.geo.alt},
                    bounds_enu=(float(xmin), float(ymin), float(xmax), float(ymax)), footprints=footprints,
                    image_png_b64=base64.b64encode(encode_png(img)).decode() if img is not None else None)


def _topdown_image(mesh, px: int):
    """``(H, W, 3)`` uint8 orthographic top view of ``mesh``, north up, covering its xy bounds:
    the T1 albedo (``perception.render.Renderer.sample_albedo``: base colour x texture x
    vertex colour) at each pixel's top-most hit, shaded by height. Ray-cast with open3d."""
    import numpy as np
    import open3d as o3d

    (xmin, ymin, zmin), (xmax, ymax, zmax) = mesh.bounds
    w = max(xmax - xmin, 1e-6)
    h = max(ymax - ymin, 1e-6)
    W = int(px)
    H = max(1, int(round(px * h / w)))
    gx, gy = np.meshgrid(xmin + (np.arange(W) + 0.5) * w / W, ymax - (np.arange(H) + 0.5) * h / H)
    rays = np.zeros((H * W, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = gx.ravel(), gy.ravel(), zmax + 10.0, -1.0
    hit = mesh.raycasting_scene().cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    fid = hit["primitive_ids"].numpy().astype(np.int64)[ok]
    bary = hit["primitive_uvs"].numpy()[ok]
    try:
        from perception.render import Renderer

        albedo = Renderer(mesh, lighting="baked").sample_albedo(fid, bary)
    except (ImportError, AttributeError) as exc:  # no renderer: flat material colours
        log.debug("top view without textures: %s", exc)
        base = np.array([m.base_color[:3] for m in mesh.materials] or [[0.6, 0.6, 0.6]], np.float32)
        albedo = base[np.minimum(mesh.face_material[fid], len(base) - 1)]
    rgb = np.full((H * W, 3), 0.1, np.float32)
    z = (zmax + 10.0) - t[ok]
    rgb[ok] = albedo * (0.75 + 0.25 * np.clip((z - zmin) / max(zmax - zmin, 1e-6), 0, 1))[:, None]
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(H, W, 3)


# --------------------------------------------------------------------------- entry point


def run_console(config: Path | None = None, result: Path | None = None) -> None:
    """``revisit console``: serve the page until Ctrl-C (live from the bus, or ``result``)."""
    from rich.console import Console

    cfg = load_config(config)
    out = Console()
    if result is not None and not Path(result).is_dir():
        raise ConsoleError(f"{result}: no such result folder")

    async def main() -> None:
        server = ConsoleServer(cfg, result=result)
        url = await server.start()
        what = f"result folder {result}" if result is not None else (
            f"bus {cfg.bus.mode} {', '.join(cfg.bus.connect + cfg.bus.listen) or '(no endpoints)'}, "
            f"vehicle {cfg.bus.prefix}/{cfg.bus.vehicle_name}")
        out.print(f"[bold green]Revisit console[/] on [link={url}]{url}[/] ({what}); Ctrl-C to stop")
        if server.token:
            out.print("commands need the access token (console.token): open the page with #token=<token>")
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # not the main thread / platform
                pass
        try:
            await stop.wait()
        finally:
            await server.stop()
        out.print("console stopped")

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        out.print("console stopped")
