"""`ceda fly`: fly a policy on multirotors (SPEC §8), registered by :func:`register`."""

from __future__ import annotations

import asyncio
import math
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

    @app.command("fly")
    def fly_cmd(
        out: Annotated[Path, typer.Option(help="Folder for the JSON (and figures).")],
        backend: Annotated[
            str, typer.Option(help="kinematic (built-in model) | mavsdk (PX4 / test vehicle).")
        ] = "kinematic",
        condition: Annotated[
            list[str] | None,
            typer.Option(
                help="nominal | battery | hazard | delay; combine with '+' or repeat "
                "(battery+delay)."
            ),
        ] = None,
        delay: Annotated[
            int | None,
            typer.Option(help="Action delay in steps (default 3 with 'delay'; adds 'delay')."),
        ] = None,
        episodes: Annotated[int, typer.Option(help="Episodes per condition.")] = 5,
        policy: Annotated[
            str, typer.Option(help="Registered policy name or checkpoint path.")
        ] = DEFAULT_POLICY,
        url: Annotated[
            list[str] | None,
            typer.Option(
                help="MAVSDK connection URL per drone, repeatable "
                "(default udpin://0.0.0.0:14540, :14541, ...)."
            ),
        ] = None,
        seed: Annotated[int, typer.Option(help="Seed of episode 0 (episode i: seed+i).")] = 0,
        sweep: Annotated[
            bool, typer.Option(help="Fly all four conditions (nominal, battery, hazard, delay).")
        ] = False,
        scenario: Annotated[str, typer.Option(help="Base scenario (SPEC §7).")] = "baseline",
        set_: Annotated[
            list[str] | None,
            typer.Option("--set", help="Override a config field, e.g. --set env.p_fail=0.6."),
        ] = None,
        altitude: Annotated[float, typer.Option(help="Flight height above ground (m).")] = 5.0,
        altitude_step: Annotated[
            float,
            typer.Option(help="Drone i flies at --altitude + i x this (m): 3-D separation."),
        ] = 0.0,
        bound: Annotated[
            bool,
            typer.Option(
                help="Also compute the lower bound on the tracking error that the calibrated "
                "dynamics allow for the flown cells (meaningful with --sync-tolerance 0)."
            ),
        ] = False,
        cell_size: Annotated[float, typer.Option(help="Metres per grid cell.")] = 2.0,
        origin: Annotated[
            str, typer.Option(help="NORTH,EAST metres of cell (0, 0) in the grid frame.")
        ] = "0,0",
        tick_hz: Annotated[float, typer.Option(help="Coordinator rate (Hz).")] = 4.0,
        max_ticks: Annotated[
            int | None, typer.Option(help="Stop the closed loop after this many ticks.")
        ] = None,
        feedforward: Annotated[
            float, typer.Option(help="Velocity feed-forward gain in [0, 1] (cells per tick).")
        ] = 0.5,
        sync_tolerance: Annotated[
            float | None,
            typer.Option(
                min=0.0,
                help="Hold the world while a vehicle lags its cell by more (m; default one "
                "cell; 0: never, the world steps at the tick rate whatever the vehicles do).",
            ),
        ] = None,
        speed_factor: Annotated[
            float,
            typer.Option(help="mavsdk: simulated seconds per wall second (PX4_SIM_SPEED_FACTOR)."),
        ] = 1.0,
        frame: Annotated[
            str,
            typer.Option(help="mavsdk: lz | shared | home (where each vehicle's origin is)."),
        ] = "lz",
        grpc_port: Annotated[
            int, typer.Option(help="mavsdk: gRPC port of drone 0's mavsdk_server (i: +i).")
        ] = 50051,
        telemetry_timeout: Annotated[
            float, typer.Option(help="Failsafe: telemetry older than this (s) -> hold, land.")
        ] = 1.0,
        figures: Annotated[
            Path | None, typer.Option(help="Folder for the figures (default: --out).")
        ] = None,
        trajectories: Annotated[
            bool, typer.Option(help="Also write every tick's positions to trajectories.npz.")
        ] = False,
        quiet: Annotated[bool, typer.Option(help="No per-episode lines.")] = False,
    ) -> None:
        """Fly a policy closed-loop on vehicles and report delivery, η and tracking error.

        The world (timers, spawning, hazards, battery, landing eligibility) stays in the
        environment; each tick the vehicles are sent to the cells it decided. See
        docs/flight.md.
        """
        from ceda.cli.common import build_env_config
        from ceda.cli.common import fail as _fail
        from ceda.env.core import VecDroneDeliveryEnv
        from ceda.errors import CedaError
        from ceda.flight import report
        from ceda.flight.backends import BACKENDS, KinematicBackend
        from ceda.flight.conditions import SWEEP, parse_condition
        from ceda.flight.coordinator import FlightConfig
        from ceda.policies.resolve import resolve_policy

        try:
            if backend not in BACKENDS:
                raise CedaError(
                    f"backend {backend!r} is unknown: choose one of {', '.join(BACKENDS)}"
                )
            if isinstance(episodes, bool) or episodes < 1:
                raise CedaError(f"episodes = {episodes} must be >= 1")
            if seed < 0:
                raise CedaError(f"seed = {seed} must be >= 0")
            if sweep:
                if condition:
                    raise CedaError(
                        f"--sweep flies {', '.join(SWEEP)}: drop --condition {condition}"
                    )
                conds = [parse_condition(c, delay if c == "delay" else None) for c in SWEEP]
            else:
                conds = [parse_condition(condition or ["nominal"], delay)]
            if backend == "kinematic":
                for opt, value, default in (
                    ("--url", url, None),
                    ("--speed-factor", speed_factor, 1.0),
                    ("--frame", frame, "lz"),
                ):
                    if value not in (default, []):
                        raise CedaError(f"{opt} {value!r} applies to --backend mavsdk only")
            env_cfg = build_env_config(scenario, set_)
            for c in conds:
                c.apply(env_cfg)  # a condition must make a valid world
            north, east = _parse_pair(origin, "--origin")
            flight = FlightConfig(
                tick_hz=tick_hz,
                altitude_m=altitude,
                altitude_step_m=altitude_step,
                cell_size_m=cell_size,
                origin_north_m=north,
                origin_east_m=east,
                feedforward_gain=feedforward,
                max_ticks=max_ticks,
                # the world never runs more than one cell ahead of a vehicle by default
                sync_tolerance_m=(
                    cell_size if sync_tolerance is None else (sync_tolerance or None)
                ),
                telemetry_timeout_s=telemetry_timeout,
            )
            pol = resolve_policy(policy, env_cfg)
            be: Any
            if backend == "kinematic":
                be = KinematicBackend(flight.grid, env_cfg.zones)
            else:
                from ceda.flight.mavsdk_backend import MavsdkBackend, import_mavsdk

                import_mavsdk()
                be = MavsdkBackend(
                    flight.grid,
                    env_cfg.zones,
                    urls=url or None,
                    grpc_base_port=grpc_port,
                    frame=frame,
                    speed_factor=speed_factor,
                )
        except (CedaError, ValueError) as exc:
            _fail(exc)

        def progress(cond: Any, i: int, log: Any) -> None:
            if quiet:
                return
            s = log.summary()
            tm, tx = s["tracking_mean_m"], s["tracking_max_m"]
            track = f"{tm:.2f} / {tx:.2f} m" if tm is not None else "n/a"
            line = (
                f"{cond.name} episode {i + 1}/{episodes} (seed {log.seed}): delivered "
                f"{s['delivered']}/{env_cfg.num_patients}, eta {s['eta']:.3f}, "
                f"collisions {s['collisions']}, tracking mean/max {track}, "
                f"{s['ticks']} ticks in {s['wall_s']:.1f} s"
            )
            if s["aborted"]:
                line += f"; ABORTED: {s['aborted']}"
            typer.echo(line)

        results: dict[str, Any] = {}
        try:
            asyncio.run(
                report.fly_conditions(
                    be, pol, env_cfg, conds, flight, episodes, seed, progress, results
                )
            )
        except KeyboardInterrupt:
            typer.secho(_interrupted(results, env_cfg.num_drones), fg=typer.colors.RED, err=True)
            raise typer.Exit(130) from None
        except CedaError as exc:  # a flight that could not start (no vehicle, ...)
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None

        _print_table(results, conds)
        meta = {
            "backend": backend,
            "policy": policy,
            "scenario": scenario,
            "overrides": list(set_ or []),
            "seed": seed,
            "episodes": episodes,
            "sweep": sweep,
        }
        if backend == "mavsdk":
            meta.update(urls=be.urls, frame=frame, speed_factor=speed_factor)
        if bound:
            meta["tracking_bound"] = report.tracking_bounds(results, env_cfg, flight)
            for name, b in meta["tracking_bound"].items():
                typer.echo(
                    f"{name}: tracking lower bound (mean, certified) {b['mean_dual_m']:.2f} m "
                    f"(best trajectory found {b['mean_primal_m']:.2f} m)"
                )
        payload = report.results_payload(results, conds, meta, env_cfg, flight)
        json_path = report.write_json(out / "flight.json", payload)
        typer.echo(f"wrote {json_path}")
        p = env_cfg.view_radius
        world = VecDroneDeliveryEnv(1, env_cfg, seed=[seed], autoreset=False)
        obstacles = world.state.obstacles[0, p : p + env_cfg.height, p : p + env_cfg.width]
        try:
            paths = report.write_figures(results, env_cfg, flight, figures or out, obstacles)
            typer.echo("wrote " + ", ".join(str(q) for q in paths))
        except ImportError as exc:
            typer.echo(f"figures skipped (install the plots extra: {exc})")
        if trajectories:
            typer.echo(f"wrote {report.write_trajectories(out / 'trajectories.npz', results)}")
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
