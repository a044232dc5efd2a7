"""Episode traces, the HTML page, GIFs and `ceda replay` (the browser test is separate)."""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from ceda import EnvConfig
from ceda.cli.main import app
from ceda.env import VecDroneDeliveryEnv
from ceda.env.types import Action
from ceda.experiments.evaluate import run_episodes
from ceda.policies import make_policy
from ceda.replay import Trace, TraceError, record_episode
from ceda.replay.html import render_html
from tests.conftest import quiet_config

runner = CliRunner()
U, D, L, R, LAND = (int(a) for a in Action)


@pytest.fixture(scope="module")
def edf_trace() -> Trace:
    return record_episode("smart_edf", EnvConfig.scenario("baseline"), 0, scenario="baseline")


@pytest.fixture(scope="module")
def random_trace() -> Trace:
    # random play blocks on obstacles and lands off-zone: the outcomes a good policy avoids;
    # started on the zones, some drone also lands (and then idles), which random play from
    # the start cells almost never does
    cfg = EnvConfig.scenario("high_network_stress", start_cells="zones")
    return record_episode("random", cfg, 1)


class Scripted:
    """Plays a fixed list of joint actions (then LAND)."""

    name = "scripted"

    def __init__(self, script: list[list[int]]) -> None:
        self.script = script
        self.t = 0

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        self.t = 0

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        row = self.script[self.t] if self.t < len(self.script) else [LAND] * env.num_drones
        self.t += 1
        return np.array([row], dtype=np.int64)


# ---------------------------------------------------------------- trace content


def test_trace_round_trips_through_json(edf_trace, tmp_path):
    path = edf_trace.save(tmp_path / "sub" / "t.json")
    again = Trace.load(path)
    assert again.to_dict() == edf_trace.to_dict()
    assert json.loads(path.read_text())["format"] == "ceda-trace"
    assert not list(path.parent.glob(".*tmp"))  # atomic write left no temporary file


def test_trace_facts_agree_with_the_env_metrics(edf_trace, random_trace):
    for tr in (edf_trace, random_trace):
        m = tr.metrics
        assert tr.num_steps == m["steps"] == len(tr.frames) - 1
        assert sum(len(f["delivered"]) for f in tr.frames) == m["delivered"]
        assert tr.frames[-1]["status"].count(2) == m["delivered"]
        assert len({j for f in tr.frames for j in f["spawned"]}) == m["spawned"]
        live = tr.live_metrics(tr.num_steps)
        for key in ("delivered", "unserved_w1", "unserved_w2", "unserved_w3"):
            assert live[key] == m[key], key
        assert live["eta"] == pytest.approx(m["eta"])
        assert live["obstacle_collisions"] == m["obstacle_collisions"]
        assert live["drone_collisions"] == m["drone_collisions"]
        assert sum(f["collisions"][2] for f in tr.frames) == m["invalid_landings"]
        assert [float(v) for v in tr.frames[-1]["landed"]] == m["landed"]
        assert tr.frames[-1]["battery"] == pytest.approx(m["battery"], abs=1e-4)
        assert (tr.end == "truncated") == (
            m["steps"] == tr.config["horizon"] and not all(tr.frames[-1]["landed"])
        )
    outcomes = {o for f in random_trace.frames[1:] for o in f["outcome"]}
    assert {"move", "fail", "block", "invalid", "idle"} <= outcomes


def test_the_trace_is_episode_zero_of_evaluate():
    cfg = EnvConfig.scenario("dense_patients")
    tr = record_episode("naive_nnpw", cfg, 3)
    assert tr.metrics == run_episodes(make_policy("naive_nnpw"), cfg, 1, seed=3)[0]
    assert record_episode(make_policy("naive_nnpw"), cfg, 3).to_dict() == {
        **tr.to_dict(),
        "policy": "naive_nnpw",
    }


def test_recorded_actions_replay_the_episode(random_trace):
    """Stepping a fresh env with the trace's actions reproduces every recorded frame."""
    cfg = random_trace.env_config()
    env = VecDroneDeliveryEnv(1, cfg, seed=[random_trace.seed], autoreset=False)
    p = cfg.view_radius
    obst = env.state.obstacles[0, p : p + cfg.height, p : p + cfg.width]
    assert (obst == random_trace.obstacle_array()).all()
    assert random_trace.roster["cell"] == env.state.roster.cell[0].tolist()
    for k in range(1, random_trace.num_steps + 1):
        f = random_trace.frames[k]
        res = env.step(np.array([f["action"]]))
        assert env.state.pos[0].tolist() == f["pos"], k
        assert env.state.status[0].tolist() == f["status"], k
        assert env.state.weight[0].tolist() == f["weight"], k
        assert res.reward[0].tolist() == pytest.approx(f["reward"], abs=1e-4), k
        hz = random_trace.hazards[random_trace.hazard_index(k)]
        assert env.state.wind_centres[0].tolist() == hz["wind"], k
        assert env.state.signal_centres[0].tolist() == hz["signal"], k
    assert res.info["episode_done"][0]


def test_outcomes_of_a_scripted_episode():
    cfg = quiet_config(landing_zones=((0, 0), (2, 0)))
    script = [[R, L], [D, U], [U, LAND], [D, D], [LAND, R], [U, L], [U, LAND]]
    tr = record_episode(Scripted(script), cfg, 0)
    got = [f["outcome"] for f in tr.frames[1:]]
    assert got == [
        ["bump", "bump"],  # both aimed at (1, 0)
        ["block", "move"],  # drone 0 tried to leave the grid
        ["move", "invalid"],  # drone 1 is not on its zone
        ["move", "move"],
        ["land", "move"],
        ["idle", "move"],
        ["idle", "land"],
    ]
    assert [f["collisions"] for f in tr.frames[1:3]] == [[0, 2, 0], [1, 0, 0]]
    assert [f["hit"] for f in tr.frames[1:3]] == [[True, True], [False, False]]
    assert tr.frames[3]["collisions"] == [0, 0, 1]
    assert (tr.metrics["drone_collisions"], tr.metrics["obstacle_collisions"]) == (2, 1)
    assert tr.end == "terminated" and tr.metrics["landed_all"] == 1.0
    assert tr.policy == "scripted"


def test_swaps_bump_and_failed_moves_fail():
    swap = record_episode(
        Scripted([[R, L], [R, L]]), quiet_config(landing_zones=((0, 0), (1, 0))), 0
    )
    assert swap.frames[1]["outcome"] == ["bump", "bump"]
    # drone 1 stays put (an invalid LAND) while drone 0 flies at it: both are hit
    zones = quiet_config(landing_zones=((0, 0), (2, 0)))
    script = [[R, U], [U, LAND], [R, LAND], [L, D], [D, LAND], [LAND, U]]
    stay = record_episode(Scripted(script), zones, 0)
    assert stay.frames[3]["outcome"] == ["bump", "invalid"]
    assert stay.frames[3]["hit"] == [True, True]
    assert stay.frames[3]["collisions"] == [0, 2, 1]
    assert stay.num_steps == len(script) and stay.metrics["landed_all"] == 1.0
    everywhere = quiet_config(num_signal_zones=1, signal_radius=10, p_fail=1.0)
    jammed = record_episode(Scripted([[U, L], [R, D]]), everywhere, 0)
    assert [f["outcome"] for f in jammed.frames[1:3]] == [["fail", "fail"], ["fail", "fail"]]
    assert jammed.frames[2]["pos"] == jammed.frames[0]["pos"]
    assert jammed.frames[3]["outcome"] == ["land", "land"]  # LAND never fails


def test_hazards_are_recorded_when_they_move(edf_trace):
    ts = [h["t"] for h in edf_trace.hazards]
    assert ts[0] == 0 and ts == sorted(ts) and len(ts) > 3
    assert all(t % edf_trace.config["hazard_refresh"] == 0 for t in ts)
    assert edf_trace.hazard_index(edf_trace.num_steps) == len(ts) - 1


def test_deliveries_name_the_drone_on_the_cell(edf_trace):
    for f in edf_trace.frames:
        for j, i in f["delivered"]:
            assert f["pos"][i] == edf_trace.roster["cell"][j]
            assert f["status"][j] == 2


# ---------------------------------------------------------------- validation


def _mutations():
    def drop(key):
        return lambda d: d.pop(key)

    def setter(path, value):
        def f(d):
            node = d
            for p in path[:-1]:
                node = node[p]
            node[path[-1]] = value

        return f

    return [
        (drop("frames"), "'frames' is missing"),
        (setter(["version"], 7), "'version' = 7"),
        (setter(["format"], "zip"), "'format'"),
        (setter(["config", "p_fail"], 5), "env.p_fail"),
        (setter(["obstacles", 3], "01"), "obstacles[3]"),
        (setter(["frames", 4, "pos"], [[99, 0], [1, 1]]), "frames[4].pos[0]"),
        (setter(["frames", 2, "outcome"], ["fly", "move"]), "frames[2].outcome"),
        (setter(["frames", 2, "t"], 9), "frames[2].t"),
        (setter(["frames", 0, "action"], [0, 0]), "frames[0].action"),
        (setter(["frames", 5, "battery"], [1.0, -3]), "frames[5].battery"),
        (setter(["frames", 5, "weight"], [1] * 7 + [4]), "frames[5].weight[7]"),
        (setter(["roster", "triage"], [1, 2]), "roster.triage"),
        (setter(["hazards", 0, "t"], 3), "hazards[0].t"),
        (setter(["metrics", "steps"], 1), "metrics.steps"),
        (lambda d: d["metrics"].pop("eta"), "metrics.'eta' is missing"),
        (lambda d: d["frames"][1].pop("reward"), "frames[1].'reward' is missing"),
    ]


@pytest.mark.parametrize(("mutate", "message"), _mutations())
def test_malformed_traces_name_the_bad_field(edf_trace, tmp_path, mutate, message):
    data = copy.deepcopy(edf_trace.to_dict())
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(TraceError) as err:
        Trace.load(path)
    assert message in str(err.value)
    assert str(path) in str(err.value)


def test_missing_and_non_json_trace_files(tmp_path):
    with pytest.raises(TraceError, match="does not exist"):
        Trace.load(tmp_path / "nope.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(TraceError, match="not valid JSON"):
        Trace.load(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("[1, 2]")
    with pytest.raises(TraceError, match="JSON object"):
        Trace.load(tmp_path / "y.json")


# ---------------------------------------------------------------- the page


def _embedded(html: str) -> dict:
    m = re.search(r'<script id="trace-data" type="application/json">(.*?)</script>', html, re.S)
    assert m is not None
    return json.loads(m.group(1))


def test_html_is_self_contained(edf_trace):
    html = render_html([edf_trace])
    assert not re.search(r"https?://", html, re.I)
    assert not re.search(r"<(link|img|iframe)\b|\bsrc\s*=|@import|url\(", html, re.I)
    for element in ("play", "slider", "step", "speed", "prev", "next", "views"):
        assert f'id="{element}"' in html
    data = _embedded(html)
    assert data["traces"] == [edf_trace.to_dict()]


def test_html_embeds_hostile_names_safely(edf_trace):
    odd = copy.copy(edf_trace)
    odd.policy = "</script><script>alert(1)</script>"
    html = render_html([odd, edf_trace])
    assert html.count("</script>") == 2  # the data block's and the viewer's, nothing else
    data = _embedded(html)
    assert data["traces"][0]["policy"] == odd.policy
    assert len(data["traces"]) == 2


# ---------------------------------------------------------------- the command


def test_cli_writes_page_trace_and_gif(tmp_path):
    from PIL import Image

    page, trace, gif = tmp_path / "ep.html", tmp_path / "t.json", tmp_path / "ep.gif"
    args = ["replay", "--policy", "naive_nnpw", "--scenario", "fast_decay", "--seed", "2"]
    extra = ["--set", "env.horizon=40", "--every", "4", "--fps", "5"]
    result = runner.invoke(
        app, [*args, *extra, "--out", str(page), "--save-trace", str(trace), "--gif", str(gif)]
    )
    assert result.exit_code == 0, result.output
    tr = Trace.load(trace)
    assert tr.scenario == "fast_decay" and tr.seed == 2 and tr.config["horizon"] == 40
    assert _embedded(page.read_text())["traces"][0] == tr.to_dict()
    with Image.open(gif) as im:
        assert im.n_frames == 11  # steps 0, 4, ..., 40
        first = np.asarray(im.convert("RGB"))
        im.seek(im.n_frames - 1)
        assert (np.asarray(im.convert("RGB")) != first).any()

    again = tmp_path / "again.html"
    result = runner.invoke(
        app, ["replay", str(trace), "--compare", "smart_edf", "--out", str(again)]
    )
    assert result.exit_code == 0, result.output
    data = _embedded(again.read_text())
    assert [t["policy"] for t in data["traces"]] == ["naive_nnpw", "smart_edf"]
    assert data["traces"][1]["seed"] == 2 and data["traces"][1]["config"] == tr.config


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "nope"], "policy 'nope' is unknown"),
        (["--compare", "nope", "--set", "env.horizon=20"], "policy 'nope' is unknown"),
        (["--scenario", "moon"], "scenario = 'moon' is unknown"),
        (["--set", "env.p_fail=3"], "env.p_fail = 3"),
        (["missing.json"], "does not exist"),
        (["bad.json"], "field 'frames' is missing"),
        (["notjson.json"], "not valid JSON"),
        (["trace.json", "--set", "env.p_fail=0.1"], "not to a TRACE file"),
        (["--policy", "missing.pt"], "missing.pt"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, monkeypatch, edf_trace, args, message):
    monkeypatch.chdir(tmp_path)
    data = edf_trace.to_dict()
    del data["frames"]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    (tmp_path / "notjson.json").write_text("<html>")
    edf_trace.save(tmp_path / "trace.json")
    result = runner.invoke(app, ["replay", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "episode.html").exists()


def test_cli_help():
    result = runner.invoke(app, ["replay", "--help"])
    assert result.exit_code == 0 and "--compare" in result.output and "--gif" in result.output


def test_cli_mp4_without_ffmpeg_says_how_to_install(tmp_path, monkeypatch):
    import ceda.replay.animate as animate

    monkeypatch.setattr(animate, "ffmpeg_path", lambda: None)
    result = runner.invoke(app, ["replay", "--mp4", str(tmp_path / "x.mp4")])
    assert result.exit_code == 2
    assert "apt-get install ffmpeg" in result.output and "Traceback" not in result.output


def test_frame_indices_keep_the_last_step():
    from ceda.replay.animate import frame_indices

    assert frame_indices(10, 4) == [0, 4, 8, 10]
    assert len(frame_indices(800)) <= 201 and frame_indices(800)[-1] == 800
