"""`ceda replay`: watch an episode as a self-contained HTML page (and a GIF or MP4)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ceda.cli.common import (
    ConfigOpt,
    ScenarioOpt,
    SetOpt,
    build_env_config,
    check_input_file,
    check_output_file,
    check_policy_spec,
    fail,
)


def register(app: typer.Typer) -> None:
    """Add this module's command(s) to the `ceda` app."""
    app.command("replay")(replay_cmd)


def replay_cmd(
    trace: Annotated[
        Path | None,
        typer.Argument(help="A saved trace (JSON); without it, --policy is recorded."),
    ] = None,
    policy: Annotated[
        str, typer.Option(help="Policy name or checkpoint path to record (no TRACE given).")
    ] = "smart_edf",
    scenario: ScenarioOpt = "baseline",
    seed: Annotated[
        int, typer.Option(min=0, help="Episode seed (episode 0 of `ceda evaluate --seed`).")
    ] = 0,
    set_: SetOpt = None,
    config: ConfigOpt = None,
    out: Annotated[Path, typer.Option(help="The HTML page to write.")] = Path("episode.html"),
    compare: Annotated[
        str | None,
        typer.Option(help="A second policy on the same episode, side by side, one slider."),
    ] = None,
    gif: Annotated[Path | None, typer.Option(help="Also write the animation as a GIF.")] = None,
    mp4: Annotated[
        Path | None, typer.Option(help="Also write an MP4 (needs an ffmpeg encoder).")
    ] = None,
    every: Annotated[
        int | None,
        typer.Option(min=1, help="GIF/MP4: draw every N-th step (default: <= 200 frames)."),
    ] = None,
    fps: Annotated[int, typer.Option(min=1, max=60, help="GIF/MP4 frames per second.")] = 10,
    save_trace: Annotated[
        Path | None,
        typer.Option(
            help="Save the recorded trace as JSON (the --compare one as NAME.compare.json)."
        ),
    ] = None,
    screenshot: Annotated[
        Path | None,
        typer.Option(help="Save a PNG of the page taken by headless Chromium (Selenium)."),
    ] = None,
    screenshot_step: Annotated[
        int | None, typer.Option(min=0, help="Step shown in the screenshot (default: half-way).")
    ] = None,
) -> None:
    """Record (or load) an episode and write it as one HTML page that plays it.

    The page is self-contained (no network): grid, obstacles, hazards as they move,
    patients by weight with timer rings, drones with battery bars and trails, deliveries,
    deaths; play/pause, speed, a step slider, keys (space, arrows) and live metrics.
    """
    from ceda.errors import CedaError
    from ceda.replay import Trace, record_episode
    from ceda.replay.html import write_html

    try:
        # every output path is checked before the episode is recorded, not when written
        for path, option in ((out, "--out"), (gif, "--gif"), (mp4, "--mp4")):
            check_output_file(path, option)
            # the encoder is chosen by the suffix: a GIF named x.mp4 would be written as MP4
            suffix = option.removeprefix("--")
            if path is not None and option != "--out" and path.suffix.lower() != f".{suffix}":
                raise CedaError(f"{option} {str(path)!r} must end in .{suffix}")
        check_output_file(save_trace, "--save-trace")
        if save_trace is not None and compare is not None:
            check_output_file(_compare_path(save_trace), "--save-trace (its --compare twin)")
        check_output_file(screenshot, "--screenshot")
        if trace is not None:
            check_input_file(trace, "TRACE")
        else:
            check_policy_spec(policy, "--policy")
        if compare is not None:
            check_policy_spec(compare, "--compare")
        if mp4 is not None:  # say so before minutes of recording, not after
            from ceda.replay.animate import FFMPEG_HINT, ffmpeg_path

            if ffmpeg_path() is None:
                raise CedaError(FFMPEG_HINT)
        if trace is not None:
            if set_ or config is not None:
                raise CedaError("--set/--config apply to a recorded episode, not to a TRACE file")
            main = Trace.load(trace)
            cfg = main.env_config()
        else:
            cfg = build_env_config(scenario, set_, config)
            main = record_episode(policy, cfg, seed, scenario=scenario)
        traces = [main]
        if compare is not None:
            traces.append(record_episode(compare, cfg, main.seed, scenario=main.scenario))
    except CedaError as exc:
        fail(exc)

    if save_trace is not None:
        main.save(save_trace)
        typer.echo(f"wrote {save_trace}")
        if len(traces) > 1:
            other = _compare_path(save_trace)
            traces[1].save(other)
            typer.echo(f"wrote {other}")
    write_html(traces, out)
    for t in traces:
        m = t.metrics
        typer.echo(
            f"{t.policy}: {t.num_steps} steps ({t.end}), delivered {m['delivered']}/"
            f"{t.num_patients}, eta {m['eta'] if m['eta'] is None else round(m['eta'], 3)}"
        )
    typer.echo(f"wrote {out}")
    try:
        for target in (gif, mp4):
            if target is not None:
                from ceda.replay.animate import write_animation

                write_animation(traces, target, fps=fps, every=every)
                typer.echo(f"wrote {target}")
        if screenshot is not None:
            from ceda.replay.browser import screenshot as take

            take(out, screenshot, screenshot_step)
            typer.echo(f"wrote {screenshot}")
    except CedaError as exc:
        fail(exc)


def _compare_path(save_trace: Path) -> Path:
    """Where ``--save-trace`` puts the ``--compare`` episode's trace."""
    return save_trace.with_name(f"{save_trace.stem}.compare{save_trace.suffix or '.json'}")
