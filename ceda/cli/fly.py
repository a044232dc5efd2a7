"""`ceda fly`: fly a policy on multirotors (SPEC §8), registered by :func:`register`."""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import threading
from pathlib import Path
from typing import Annotated, Any

import typer

from ceda.flight.coordinator import DEFAULT_POLICY


def _parse_pair(text: str, what: str) -> tuple[float, float]:
    from ceda.errors import CedaError

    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = float(parts[0]), float(parts[1])
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError
    except ValueError:
        raise CedaError(f"{what} {text!r} must be two numbers 'NORTH,EAST' (metres)") from None
    return a, b


def register(app: typer.Typer) -> None:
    """Add `ceda fly` to the `ceda` app."""
    app.command("fly")(fly_cmd)


# the options of `ceda fly` (its signature below stays one line per option)
OutOpt = Annotated[Path, typer.Option(help="Folder for the JSON (and figures).")]
BackendOpt = Annotated[
    str, typer.Option(help="kinematic (built-in model) | mavsdk (PX4 / test vehicle).")
]
ConditionOpt = Annotated[
    list[str] | None,
    typer.Option(
        help="nominal | battery | hazard | delay; combine with '+' or repeat (battery+delay)."
    ),
]
DelayOpt = Annotated[
    int | None, typer.Option(help="Action delay in steps (default 3 with 'delay'; adds 'delay').")
]
EpisodesOpt = Annotated[int, typer.Option(help="Episodes per condition.")]
PolicyOpt = Annotated[str, typer.Option(help="Registered policy name or checkpoint path.")]
UrlOpt = Annotated[
    list[str] | None,
    typer.Option(
        help="MAVSDK connection URL per drone, repeatable "
        "(default udpin://0.0.0.0:14540, :14541, ...)."
    ),
]
SeedOpt = Annotated[int, typer.Option(help="Seed of episode 0 (episode i: seed+i).")]
SweepOpt = Annotated[
    bool, typer.Option(help="Fly all four conditions (nominal, battery, hazard, delay).")
]
ScenarioOpt = Annotated[str, typer.Option(help="Base scenario (SPEC §7).")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config field, e.g. --set env.p_fail=0.6."),
]
AltitudeOpt = Annotated[float, typer.Option(help="Flight height above ground (m).")]
AltitudeStepOpt = Annotated[
    float | None,
    typer.Option(
        help="Altitude layers: drone i flies at --altitude + i x this (m), 0 (one shared "
        "altitude) or in [0.5, 20]; default 0 for up to 2 drones, 1 beyond."
    ),
]
MaxAltitudeOpt = Annotated[
    float, typer.Option(help="No layer and no return leg above this (m above ground).")
]
BoundOpt = Annotated[
    bool,
    typer.Option(
        help="Also compute the lower bound on the tracking error that the calibrated dynamics "
        "allow for the flown cells (meaningful with --pacing fixed)."
    ),
]
CellSizeOpt = Annotated[float, typer.Option(help="Metres per grid cell.")]
OriginOpt = Annotated[str, typer.Option(help="NORTH,EAST metres of cell (0, 0) in the grid frame.")]
TickOpt = Annotated[float, typer.Option(help="Coordinator rate (Hz).")]
MaxTicksOpt = Annotated[
    int | None, typer.Option(help="Stop the closed loop after this many ticks.")
]
LookaheadOpt = Annotated[
    int | None,
    typer.Option(
        min=0,
        max=50,
        help="World steps the world runs ahead of its vehicles, which are led along its exact "
        "next cells (default: FlightConfig's). It is also a reaction delay of as many steps "
        "to events from outside the simulated world (docs/flight.md, 'Lookahead').",
    ),
]
PacingOpt = Annotated[
    str | None,
    typer.Option(
        help="When the world steps: paced (default: at the pace the vehicles can follow along "
        "their paths) | hold (every tick unless a vehicle lags its cell by --sync-tolerance) "
        "| fixed (every tick, 4 Hz)."
    ),
]
StartOpt = Annotated[
    str,
    typer.Option(
        help="fixed pacing: flying (the world's clock starts as every vehicle passes its start "
        "cell at the world's pace, after a run-up) | standing (at rest on the start cells)."
    ),
]
SetpointsOpt = Annotated[
    str,
    typer.Option(
        help="path (stream position, velocity, acceleration along the cells ahead) | cell "
        "(the cell's centre once per tick with --feedforward)."
    ),
]
FeedforwardOpt = Annotated[
    float, typer.Option(help="cell setpoints: velocity feed-forward gain in [0, 1] (cells/tick).")
]
SyncOpt = Annotated[
    float | None,
    typer.Option(  # no min=: typer's range message would not name a NaN (checked in _setup)
        help="hold pacing: the lag that holds the world (m; default one cell). 0: the fixed "
        "4 Hz world (--pacing fixed).",
    ),
]
SpeedFactorOpt = Annotated[
    float, typer.Option(help="mavsdk: simulated seconds per wall second (PX4_SIM_SPEED_FACTOR).")
]
FrameOpt = Annotated[
    str, typer.Option(help="mavsdk: lz | shared | home (where each vehicle's origin is).")
]
GrpcOpt = Annotated[int, typer.Option(help="mavsdk: gRPC port of drone 0's mavsdk_server (i: +i).")]
MavlinkPortOpt = Annotated[
    int,
    typer.Option(
        help="mavsdk: UDP port drone 0's link listens on (i: +i; PX4 SITL instance i sends to "
        "14540 + i). Or give --url per drone."
    ),
]
SysidsOpt = Annotated[
    str | None,
    typer.Option(
        help="mavsdk: MAVLink system id expected on each drone's link, comma-separated "
        "(default 1,2,...: PX4 SITL instance i is system i + 1); 'any' skips the check."
    ),
]
TelemetryOpt = Annotated[
    float, typer.Option(help="Failsafe: telemetry older than this (s) -> hold, land.")
]
FiguresOpt = Annotated[Path | None, typer.Option(help="Folder for the figures (default: --out).")]
TrajectoriesOpt = Annotated[
    bool, typer.Option(help="Also write every tick's positions to trajectories.npz.")
]
QuietOpt = Annotated[bool, typer.Option(help="No per-episode lines.")]


def fly_cmd(
    out: OutOpt,
    backend: BackendOpt = "kinematic",
    condition: ConditionOpt = None,
    delay: DelayOpt = None,
    episodes: EpisodesOpt = 5,
    policy: PolicyOpt = DEFAULT_POLICY,
    url: UrlOpt = None,
    seed: SeedOpt = 0,
    sweep: SweepOpt = False,
    scenario: ScenarioOpt = "baseline",
    set_: SetOpt = None,
    altitude: AltitudeOpt = 5.0,
    altitude_step: AltitudeStepOpt = None,
    max_altitude: MaxAltitudeOpt = 50.0,
    bound: BoundOpt = False,
    cell_size: CellSizeOpt = 2.0,
    origin: OriginOpt = "0,0",
    tick_hz: TickOpt = 4.0,
    max_ticks: MaxTicksOpt = None,
    lookahead: LookaheadOpt = None,
    pacing: PacingOpt = None,
    start: StartOpt = "flying",
    setpoints: SetpointsOpt = "path",
    feedforward: FeedforwardOpt = 0.5,
    sync_tolerance: SyncOpt = None,
    speed_factor: SpeedFactorOpt = 1.0,
    frame: FrameOpt = "lz",
    grpc_port: GrpcOpt = 50051,
    mavlink_port: MavlinkPortOpt = 14540,
    sysids: SysidsOpt = None,
    telemetry_timeout: TelemetryOpt = 1.0,
    figures: FiguresOpt = None,
    trajectories: TrajectoriesOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fly a policy closed-loop on vehicles and report delivery, η and tracking error.

    The world (timers, spawning, hazards, battery, landing eligibility) stays in the
    environment; each tick the vehicles are led towards the cells it decided. See
    docs/flight.md.
    """
    opts = dict(locals())
    from ceda.cli.common import fail
    from ceda.errors import CedaError

    try:
        run = _setup(opts)
    except (CedaError, ValueError) as exc:
        fail(exc)
    results, status = _fly(run, episodes, quiet)
    _report(run, results, opts, status)


def _setup(o: dict[str, Any]) -> dict[str, Any]:
    """Check the options and build the world, the flight config, the policy, the backend."""
    from ceda.cli.common import build_env_config, check_output_dir, check_policy_spec
    from ceda.errors import CedaError
    from ceda.flight.backends import BACKENDS, KinematicBackend
    from ceda.flight.conditions import SWEEP, parse_condition
    from ceda.policies.resolve import resolve_policy

    if o["backend"] not in BACKENDS:
        raise CedaError(f"backend {o['backend']!r} is unknown: choose one of {', '.join(BACKENDS)}")
    if isinstance(o["episodes"], bool) or o["episodes"] < 1:
        raise CedaError(f"episodes = {o['episodes']} must be >= 1")
    if o["seed"] < 0:
        raise CedaError(f"seed = {o['seed']} must be >= 0")
    # the output folders first: a bad one would fail only after the episodes were flown
    check_output_dir(o["out"], "--out")
    check_output_dir(o["figures"], "--figures")
    check_policy_spec(o["policy"], "--policy")
    tol = o["sync_tolerance"]
    if tol is not None and not (math.isfinite(tol) and tol >= 0):  # NaN passes a min=
        raise CedaError(f"--sync-tolerance {tol} must be a finite number >= 0 (metres)")
    if o["sweep"]:
        if o["condition"]:
            raise CedaError(f"--sweep flies {', '.join(SWEEP)}: drop --condition {o['condition']}")
        conds = [parse_condition(c, o["delay"] if c == "delay" else None) for c in SWEEP]
    else:
        conds = [parse_condition(o["condition"] or ["nominal"], o["delay"])]
    if o["backend"] == "kinematic":
        for opt, key, default in (
            ("--url", "url", None),
            ("--speed-factor", "speed_factor", 1.0),
            ("--frame", "frame", "lz"),
            ("--mavlink-port", "mavlink_port", 14540),
            ("--sysids", "sysids", None),
        ):
            if o[key] not in (default, []):
                raise CedaError(f"{opt} {o[key]!r} applies to --backend mavsdk only")
    env_cfg = build_env_config(o["scenario"], o["set_"])
    for c in conds:
        horizon = c.apply(env_cfg).horizon  # a condition must make a valid world
        # a delay of a whole episode or more: no action would ever reach the vehicles
        if c.delay >= horizon:
            raise CedaError(
                f"--delay {c.delay} is out of range [0, {horizon - 1}]: the episode lasts "
                f"{horizon} steps (env.horizon)"
            )
    flight = _flight_config(o)
    flight.check_fleet(env_cfg.num_drones)
    pol = resolve_policy(o["policy"], env_cfg)
    if o["backend"] == "kinematic":
        be: Any = KinematicBackend(flight.grid, env_cfg.zones)
    else:
        be = _mavsdk_backend(o, flight, env_cfg)
    return {
        "conds": conds,
        "env": env_cfg,
        "flight": flight,
        "policy": pol,
        "backend": be,
        "seed": o["seed"],
    }


def _mavsdk_backend(o: dict[str, Any], flight: Any, env_cfg: Any) -> Any:
    """One mavsdk_server per drone, its MAVLink and gRPC ports derived from drone 0's."""
    from ceda.errors import CedaError
    from ceda.flight.mavsdk_backend import (
        DEFAULT_BASE_PORT,
        MavsdkBackend,
        default_urls,
        import_mavsdk,
    )

    n = env_cfg.num_drones
    if o["url"] and o["mavlink_port"] != DEFAULT_BASE_PORT:
        raise CedaError(f"--url {o['url']} names every link: drop --mavlink-port")
    urls = o["url"] or default_urls(n, o["mavlink_port"])
    text = o["sysids"]
    ids = None if text in (None, "any") else _parse_sysids(text, n)
    backend = MavsdkBackend(  # its checks need no MAVSDK: they name a bad value first
        flight.grid,
        env_cfg.zones,
        urls=urls,
        grpc_base_port=o["grpc_port"],
        sysids=ids,
        check_sysids=text != "any",
        frame=o["frame"],
        speed_factor=o["speed_factor"],
    )
    import_mavsdk()
    return backend


def _parse_sysids(text: str, n: int) -> list[int]:
    from ceda.errors import CedaError

    parts = [p.strip() for p in text.split(",")]
    if len(parts) != n or not all(p.isdigit() and 1 <= int(p) <= 255 for p in parts):
        raise CedaError(
            f"--sysids {text!r} must be {n} system ids in [1, 255], comma-separated (one per "
            "drone), or 'any'"
        )
    return [int(p) for p in parts]


def _flight_config(o: dict[str, Any]) -> Any:
    from ceda.errors import CedaError
    from ceda.flight.coordinator import FlightConfig

    pacing, tol = o["pacing"], o["sync_tolerance"]
    if tol == 0:  # `--sync-tolerance 0`: the world never waits
        if pacing not in (None, "fixed"):
            raise CedaError(f"--sync-tolerance 0 is the fixed world: drop --pacing {pacing}")
        pacing = "fixed"
    north, east = _parse_pair(o["origin"], "--origin")
    extra: dict[str, Any] = {}
    if o["lookahead"] is not None:
        extra["lookahead_steps"] = o["lookahead"]
    return FlightConfig(
        tick_hz=o["tick_hz"],
        altitude_m=o["altitude"],
        altitude_step_m=o["altitude_step"],
        max_altitude_m=o["max_altitude"],
        cell_size_m=o["cell_size"],
        origin_north_m=north,
        origin_east_m=east,
        pacing=pacing or "paced",
        fixed_start=o["start"],
        setpoints=o["setpoints"],
        feedforward_gain=o["feedforward"],
        max_ticks=o["max_ticks"],
        # hold pacing: the world never runs more than one cell ahead of a vehicle by default
        sync_tolerance_m=tol if tol else o["cell_size"],
        telemetry_timeout_s=o["telemetry_timeout"],
        **extra,
    )


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    """``value`` formatted, or "n/a" where it is missing (an episode that flew no ticks)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:{spec}}{unit}"


def _progress_line(cond: Any, i: int, episodes: int, log: Any, roster: int) -> str:
    s = log.summary()
    tm, tx = s["tracking_mean_m"], s["tracking_max_m"]
    track = f"{_fmt(tm, '.2f')} / {_fmt(tx, '.2f')} m" if tm is not None else "n/a"
    held = _fmt(s["held"], ".0%")
    # delivered out of the patients that appeared (the roster's rest never spawned)
    line = (
        f"{cond.name} episode {i + 1}/{episodes} (seed {log.seed}): delivered "
        f"{_fmt(s.get('delivered'), 'd')} of {_fmt(s.get('spawned'), 'd')} spawned "
        f"(roster {roster}), eta {_fmt(s.get('eta'), '.3f')}, "
        f"collisions {_fmt(s['collisions'], 'd')}, tracking mean/max {track}, held {held}, "
        f"{s['ticks']} ticks in {s['wall_s']:.1f} s"
    )
    if s["overruns"]:
        why = ", ".join(f"{k} {v}" for k, v in sorted(s["overrun_why"].items()))
        line += f", overruns {s['overruns']} ({why})"
    if s["aborted"]:
        line += f"; ABORTED: {s['aborted']}"
    return line


def _fly(run: dict[str, Any], episodes: int, quiet: bool) -> tuple[dict[str, Any], str]:
    """Every condition's episodes, and how the run ended (completed, aborted or
    interrupted); Ctrl-C lands the vehicles, and the record is still written."""
    from ceda.errors import CedaError
    from ceda.flight import report

    env_cfg = run["env"]

    def progress(cond: Any, i: int, log: Any) -> None:
        if not quiet:
            typer.echo(_progress_line(cond, i, episodes, log, env_cfg.num_patients))

    results: dict[str, Any] = {}
    interrupted = threading.Event()

    async def main() -> None:
        coro = report.fly_conditions(
            run["backend"],
            run["policy"],
            env_cfg,
            run["conds"],
            run["flight"],
            episodes,
            run["seed"],
            progress,
            results,
            stop=interrupted.is_set,
        )
        task, loop = asyncio.current_task(), asyncio.get_running_loop()
        assert task is not None

        def on_sigint() -> None:
            if interrupted.is_set():  # a second Ctrl-C: stop now, as asyncio.run does
                raise KeyboardInterrupt
            interrupted.set()  # polled every tick: the landing does not hang on the cancel
            task.cancel()

        # where the platform has no loop signal handlers, asyncio.run's handler stays
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGINT, on_sigint)
        try:
            await coro
        finally:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(signal.SIGINT)

    try:
        asyncio.run(main())
        if interrupted.is_set():  # the cancel was lost and the run still ended
            raise KeyboardInterrupt
    except (KeyboardInterrupt, asyncio.CancelledError):
        typer.secho(_interrupted(results, env_cfg.num_drones), fg=typer.colors.RED, err=True)
        return results, "interrupted"  # the record is written, then exit 130
    except CedaError as exc:  # a flight that could not start (no vehicle, ...)
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    aborted = any(log.aborted for logs in results.values() for log in logs)
    return results, "aborted" if aborted else "completed"


def _report(run: dict[str, Any], results: dict[str, Any], o: dict[str, Any], status: str) -> None:
    """The table, the JSON, the figures, whatever ``status`` the run ended with (completed,
    aborted, interrupted); then exit 1 if an episode was aborted, 130 if interrupted."""
    from ceda.env.core import VecDroneDeliveryEnv
    from ceda.flight import report

    env_cfg, flight, conds, be = run["env"], run["flight"], run["conds"], run["backend"]
    out = o["out"]
    _print_table(results, conds)
    meta: dict[str, Any] = {
        key: o[key] for key in ("backend", "policy", "scenario", "seed", "episodes", "sweep")
    }
    meta["status"] = status
    meta["conditions_not_flown"] = [c.name for c in conds if not results.get(c.name)]
    meta["overrides"] = list(o["set_"] or [])
    if o["backend"] == "mavsdk":
        meta.update(
            urls=be.urls,
            grpc_ports=be.grpc_ports,
            system_ids=be.system_ids,  # what each link's vehicle said (None: not checked)
            frame=o["frame"],
            speed_factor=o["speed_factor"],
        )
    if o["bound"]:
        meta["tracking_bound"] = report.tracking_bounds(results, env_cfg, flight)
        for name, b in meta["tracking_bound"].items():
            typer.echo(
                f"{name}: tracking lower bound (mean, certified) "
                f"{_fmt(b['mean_dual_m'], '.2f', ' m')} (best trajectory found "
                f"{_fmt(b['mean_primal_m'], '.2f', ' m')}, {b['episodes']} episodes with ticks)"
            )
    # the record first: it is what a second Ctrl-C must not cost
    payload = report.results_payload(results, conds, meta, env_cfg, flight)
    typer.echo(f"wrote {report.write_json(out / 'flight.json', payload)} ({status})")
    if not any(results.values()):
        typer.echo("figures skipped (no episode flew)")
    else:
        p = env_cfg.view_radius
        world = VecDroneDeliveryEnv(1, env_cfg, seed=[o["seed"]], autoreset=False)
        obstacles = world.state.obstacles[0, p : p + env_cfg.height, p : p + env_cfg.width]
        try:
            paths = report.write_figures(results, env_cfg, flight, o["figures"] or out, obstacles)
            typer.echo("wrote " + ", ".join(str(q) for q in paths))
        except ImportError as exc:
            typer.echo(f"figures skipped (install the plots extra: {exc})")
    if o["trajectories"]:
        typer.echo(f"wrote {report.write_trajectories(out / 'trajectories.npz', results)}")
    if status == "interrupted":
        raise typer.Exit(130)
    aborted = [log.aborted for logs in results.values() for log in logs if log.aborted]
    if aborted:
        typer.secho(f"aborted: {aborted[0]}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1)


def _interrupted(results: dict[str, Any], n: int) -> str:
    """What Ctrl-C did: per vehicle, whether it acknowledged the landing command and
    whether it was seen on the ground and disarmed (never claimed without its word)."""
    logs = [log for logs in results.values() for log in logs]
    if not logs:
        return "interrupted before any vehicle flew"
    log = logs[-1]
    parts = []
    for i in range(n):
        acked = log.land_acked.get(i)
        down = log.vehicles_down[i] if i < len(log.vehicles_down) else None
        if down:
            parts.append(f"drone {i} on the ground, disarmed")
        elif acked:
            parts.append(f"drone {i} acknowledged the landing (not seen on the ground yet)")
        else:
            parts.append(f"drone {i} did NOT acknowledge a landing command")
    return "interrupted: " + "; ".join(parts)


def _print_table(results: dict[str, Any], conds: list[Any]) -> None:
    from rich.table import Table

    from ceda.cli.tables import print_table
    from ceda.flight.report import condition_summary

    table = Table(title="flight: mean over episodes [min, max]")
    cols = (
        ("delivery_rate", "delivery rate", 3),
        ("eta", "η", 3),
        ("high_acuity_rate", "high acuity", 3),
        ("collisions", "collisions", 2),
        ("tracking_mean_m", "track mean m", 2),
        ("tracking_max_m", "track max m", 2),
        ("held", "held", 2),
        ("landed_all", "world: all landed", 2),
        ("vehicles_landed", "vehicles down", 2),
        ("min_separation_m", "min sep m", 1),
    )
    table.add_column("condition", style="bold")
    table.add_column("episodes", justify="right")
    for _, label, _ in cols:
        table.add_column(label, justify="right")
    for cond in conds:
        logs = results.get(cond.name)
        if not logs:
            continue
        s = condition_summary(logs)
        cells = []
        for key, _, digits in cols:
            st = s[key]
            if st["mean"] is None:
                cells.append("n/a")
            elif key == "tracking_max_m":
                cells.append(f"{st['max']:.{digits}f}")
            elif key == "min_separation_m":
                cells.append(f"{st['min']:.{digits}f}")
            else:
                cells.append(
                    f"{st['mean']:.{digits}f} [{st['min']:.{digits}f}, {st['max']:.{digits}f}]"
                )
        table.add_row(cond.name, str(len(logs)), *cells)
    print_table(table)
