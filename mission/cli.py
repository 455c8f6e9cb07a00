"""The ``revisit`` command line. Each command is a thin wrapper over one module's
entry point; errors a user can fix (a bad scene, a bad config) print one clear message
and exit with status 2 instead of a traceback."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Revisit: fly a drone only where the city has changed.")
scene_app = typer.Typer(no_args_is_help=True, help="Make scene bundles (rehearsal worlds).")
app.add_typer(scene_app, name="scene")
err = Console(stderr=True)

DEFAULT_CFG = Path("field_configs/rehearsal.yaml")


def _fail(exc: Exception) -> None:
    err.print(f"[bold red]error:[/] {exc}")
    raise typer.Exit(2)


def _user_errors() -> tuple[type[Exception], ...]:
    from mission.config import ConfigError
    from planning.scene import SceneError

    extra: list[type[Exception]] = []
    try:
        from mission.errors import RevisitError

        extra.append(RevisitError)
    except ImportError:
        pass
    return (ConfigError, SceneError, *extra)


def _run(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except _user_errors() as exc:
        _fail(exc)


@app.command()
def plan(
    scene_dir: Path = typer.Argument(..., help="scene bundle folder (scene.yaml, t1.glb)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="field config YAML (default: the embedded rehearsal.yaml)"),
    out: Path = typer.Option(Path("out/plan"), "--out", "-o", help="output folder"),
) -> None:
    """Plan the prior path of a T1 scene and export it (JSON, .plan, .waypoints, GeoJSON, PNG)."""
    from mission.plan_cmd import run_plan

    _run(run_plan, scene_dir, config, out)


KINDS_OPTION = typer.Option("", "--kinds", help="comma-separated change kinds to cycle through (default: added, "
                            "removed, raised, extended, excavated; also: rebuilt)")


def _kinds(text: str) -> tuple[str, ...] | None:
    return tuple(k.strip() for k in text.split(",") if k.strip()) or None


@scene_app.command("synth")
def scene_synth(
    out: Path = typer.Option(..., "--out", "-o", help="bundle folder to write"),
    size: float = typer.Option(600.0, "--size", help="side of the square site in metres"),
    changes: int = typer.Option(6, "--changes", help="number of ground-truth changes"),
    seed: int = typer.Option(0, "--seed", help="random seed"),
    relief: float = typer.Option(0.0, "--relief", help="the site stands on a hillside rising this much (m; 0: flat)"),
    base_z: float = typer.Option(0.0, "--base-z", help="height of the ground's low side above the origin (m)"),
    kinds: str = KINDS_OPTION,
) -> None:
    """Generate a synthetic textured, labelled city (T1, T2, ground-truth hulls)."""
    from mission.world.synth import synth_bundle

    _run(synth_bundle, out, size=size, n_changes=changes, seed=seed, relief_m=relief, base_z=base_z,
         kinds=_kinds(kinds))


@scene_app.command("from-footprints")
def scene_from_footprints(
    footprints: Path = typer.Argument(..., help="building footprints (.geojson or .gpkg) with optional height"),
    out: Path = typer.Option(..., "--out", "-o", help="bundle folder to write"),
    changes: int = typer.Option(6, "--changes", help="number of ground-truth changes"),
    seed: int = typer.Option(0, "--seed", help="random seed"),
    relief: float = typer.Option(0.0, "--relief", help="the site stands on a hillside rising this much (m; 0: flat)"),
    base_z: float = typer.Option(0.0, "--base-z", help="height of the ground's low side above the origin (m)"),
    kinds: str = KINDS_OPTION,
) -> None:
    """Build a scene bundle from real building footprints."""
    from mission.world.synth import footprints_bundle

    _run(footprints_bundle, footprints, out, n_changes=changes, seed=seed, relief_m=relief, base_z=base_z,
         kinds=_kinds(kinds))


@scene_app.command("blocks")
def scene_blocks(
    out: Path = typer.Option(..., "--out", "-o", help="bundle folder to write"),
    blocks: int = typer.Option(3, "--blocks", help="blocks per side (84 x 68 m each, 18 m streets)"),
    changes: int = typer.Option(5, "--changes", help="number of ground-truth changes"),
    seed: int = typer.Option(0, "--seed", help="random seed"),
    relief: float = typer.Option(0.0, "--relief", help="the site stands on a hillside rising this much (m; 0: flat)"),
    base_z: float = typer.Option(0.0, "--base-z", help="height of the ground's low side above the origin (m)"),
    kinds: str = KINDS_OPTION,
) -> None:
    """A city centre of perimeter blocks: neighbours share walls (footprints kept beside it)."""
    from mission.world.synth import blocks_bundle

    _run(blocks_bundle, out, n_blocks=blocks, n_changes=changes, seed=seed, relief_m=relief, base_z=base_z,
         kinds=_kinds(kinds))


@app.command()
def rehearse(
    scene_dir: Optional[Path] = typer.Argument(None, help="scene bundle with t2 (default: the bundled demo scene)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="field config YAML"),
    out: Path = typer.Option(Path("out/rehearsal"), "--out", "-o", help="result folder"),
    method: str = typer.Option("revisit", "--method", help="revisit | rd2 | rd3 | full (baselines)"),
    watch: bool = typer.Option(True, "--watch/--no-watch", help="publish on the config's Zenoh bus for `revisit console`"),
) -> None:
    """Fly the closed loop in the rehearsal world and write the result folder."""
    from mission.rehearsal import run_rehearsal

    _run(run_rehearsal, scene_dir, config, out, method=method, watch=watch)


@app.command()
def evaluate(
    out_dir: Path = typer.Argument(..., help="result folder of a rehearsal or a flight"),
    scene: Path = typer.Option(..., "--scene", help="scene bundle with ground-truth changes"),
) -> None:
    """Score a result folder against ground truth (volume IoU, detected/missed/false)."""
    from mission.evaluate import run_evaluate

    _run(run_evaluate, out_dir, scene)


@app.command()
def replay(
    result_dir: Path = typer.Argument(..., help="result folder of a rehearsal or a flight (frames/, log.jsonl)"),
    out: Path = typer.Option(..., "--out", "-o", help="new result folder to write"),
    scene: Optional[Path] = typer.Option(None, "--scene", help="T1 scene bundle (default: the one the source names)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c",
                                          help="config whose perception settings to use (default: the source's)"),
) -> None:
    """Run perception and tracking again on a flown folder's frames (same images, same
    exploration decisions): reproduce a flight's hulls, or compare perception settings."""
    from mission.replay import run_replay

    _run(run_replay, result_dir, out, scene_dir=scene, config=config)


@app.command()
def fly(
    scene_dir: Optional[Path] = typer.Argument(None, help="scene bundle (T1)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="vehicle field config YAML"),
    out: Path = typer.Option(Path("out/flight"), "--out", "-o", help="result folder"),
    resume: Optional[Path] = typer.Option(None, "--resume", help="resume the flight journalled in this result folder"),
    yes: bool = typer.Option(False, "--yes", help="confirm take-off without asking (rehearsal, tests)"),
) -> None:
    """Fly a real (or SITL) vehicle through MAVSDK; frames arrive over Zenoh."""
    from mission.controller import run_fly

    _run(run_fly, scene_dir, config, out, resume=resume, yes=yes)


@app.command()
def camera(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="field config YAML"),
    backend: str = typer.Option("sim", "--backend", help="sim | opencv | replay"),
    scene: Optional[Path] = typer.Option(None, "--scene", help="scene bundle with t2 (sim back end)"),
    source: Optional[str] = typer.Option(None, "--source", help="device / stream URL (opencv) or folder (replay)"),
    mavlink: Optional[str] = typer.Option(None, "--mavlink", help="read the vehicle's pose from this MAVLink stream, "
                                          "e.g. udpin://127.0.0.1:14601 (sitl-lite --extra-port 14601); default: "
                                          "camera_node.mavlink of the config, else the pose in each request"),
) -> None:
    """The drone-side camera node: answers capture requests over Zenoh."""
    from mission.camera_node import run_camera

    _run(run_camera, config, backend=backend, scene=scene, source=source, mavlink=mavlink)


@app.command("sitl-lite")
def sitl_lite(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="field config YAML"),
    scene: Optional[Path] = typer.Option(None, "--scene", help="scene bundle (home position)"),
    port: int = typer.Option(14540, "--port", help="UDP port the ground station listens on"),
    speedup: float = typer.Option(1.0, "--speedup", help="simulated-time speed-up"),
    extra_port: list[int] = typer.Option([], "--extra-port", help="also send MAVLink to this UDP port (e.g. a camera node)"),
) -> None:
    """A MAVLink autopilot emulator for tests and rehearsal (not a flight controller)."""
    from mission.sitl.emulator import run_sitl_lite

    _run(run_sitl_lite, config, scene=scene, port=port, speedup=speedup, extra_ports=tuple(extra_port))


@app.command()
def console(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="field config YAML"),
    result: Optional[Path] = typer.Option(None, "--result", help="open a finished result folder"),
) -> None:
    """The ground-station operator console (web page on 127.0.0.1 by default)."""
    from mission.console.server import run_console

    _run(run_console, config, result=result)


@app.command("command")
def operator_command(
    name: str = typer.Argument(..., help="start | pause | resume | abort (abort = return to launch)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="field config YAML (bus endpoints, console token)"),
    yes: bool = typer.Option(False, "--yes", help="do not ask for confirmation"),
) -> None:
    """Send an operator command to the running controller over Zenoh and show its outcome."""
    from mission.bus import BusError, send_operator_command
    from mission.config import load_config

    cfg = _run(load_config, config)
    if not yes and not typer.confirm(f"send '{name}' to the vehicle?"):
        raise typer.Exit(1)
    try:
        cmd, ack = send_operator_command(cfg.bus, name, token=cfg.console.token)
    except BusError as exc:
        _fail(exc)
    if ack is None:
        err.print(f"[yellow]no acknowledgement for '{name}' (id {cmd.id}) within the timeout[/]")
        raise typer.Exit(1)
    style = "green" if ack.accepted else "red"
    Console().print(f"[{style}]{name}: {'accepted' if ack.accepted else 'refused'}[/] state={ack.state} {ack.message or ''}")
    if not ack.accepted:
        raise typer.Exit(1)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
