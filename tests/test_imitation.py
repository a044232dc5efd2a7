"""The DAgger trainer (``ceda train-imitate``): labels, loss, backends, resume, CLI."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ceda.agents.imitation import Aggregate, ImitationConfig, fy_loss, train_imitation
from ceda.agents.labels import label_sets, labelled_episodes, labels_job
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import SetPolicy
from ceda.agents.worlds import scenario_config
from ceda.config import EnvConfig, RewardConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.types import PatientStatus
from ceda.errors import ConfigError
from ceda.policies.resolve import resolve_policy

SMALL = EnvConfig(
    width=16,
    height=16,
    num_obstacles=10,
    num_drones=2,
    num_patients=6,
    n_init=2,
    spawn_interval=15,
    t_max=40,
    horizon=90,
)


def test_labels_follow_the_oracles_route_heads() -> None:
    """Each airborne drone's label is the oracle's next patient when that patient is
    active, and the waiting choices nearest its cell when it is still to spawn."""
    world = scenario_config("golden_hour", RewardConfig())
    env = VecDroneDeliveryEnv(2, world, seed=[7, 8], autoreset=False)
    oracle = resolve_policy("oracle", world)
    oracle.reset(env)
    learner = SetPolicy(SetQNetwork(mix=False))
    learner.reset(env)
    obs = env.observations
    checked = {"active": 0, "pending": 0}
    for _ in range(60):
        moves = oracle.act(obs, env)
        _, _, _, legal = learner.decide(env)
        labels = label_sets(oracle, env, learner, legal)
        s, space = env.state, learner.space
        for e in range(2):
            for i, route in enumerate(oracle.routes(e)):
                if s.landed[e, i] or not route or oracle._returning[e, i]:
                    continue
                head = route[0]
                if s.status[e, head] == PatientStatus.ACTIVE and legal[e, i, head]:
                    assert np.flatnonzero(labels[e, i]).tolist() == [head]
                    checked["active"] += 1
                elif s.status[e, head] == PatientStatus.PENDING:
                    chosen = np.flatnonzero(labels[e, i])
                    assert chosen.size and all(space.hold <= c < space.land for c in chosen)
                    checked["pending"] += 1
        assert (labels <= legal).all()  # never an illegal label
        assert labels[~env.state.landed].any(-1).all()  # every airborne drone has one
        learner.execute(learner.choice, np.ones(2, bool), env)
        obs = env.step(moves).obs
    assert checked["active"] > 20 and checked["pending"] > 0


def test_with_a_planner_the_plan_is_labelled_where_it_agrees_or_the_oracle_idles() -> None:
    world = scenario_config("golden_hour", RewardConfig())
    env = VecDroneDeliveryEnv(2, world, seed=[5, 6], autoreset=False)
    oracle = resolve_policy("oracle", world)
    oracle.reset(env)
    learner = SetPolicy(SetQNetwork(mix=False, plan=True), planner="smart_nnpw+relocate")
    learner.reset(env)
    obs = env.observations
    agreed = idle = 0
    for _ in range(60):
        moves = oracle.act(obs, env)
        _, _, _, legal = learner.decide(env)
        labels = label_sets(oracle, env, learner, legal)
        s, space = env.state, learner.space
        pending = (s.status == PatientStatus.PENDING).any(1)
        for e in range(2):
            for i, route in enumerate(oracle.routes(e)):
                if s.landed[e, i] or oracle._returning[e, i]:
                    continue
                if route and s.status[e, route[0]] == PatientStatus.ACTIVE:
                    j = route[0]
                    assert labels[e, i, space.plan] == (space.plan_patient[e, i] == j)
                    agreed += int(space.plan_patient[e, i] == j)
                elif not route and pending[e]:
                    assert labels[e, i, space.plan]
                    idle += 1
        learner.execute(learner.choice, np.ones(2, bool), env)
        obs = env.step(moves).obs
    assert agreed > 10 and idle > 0


def test_fy_loss_is_the_softmax_likelihood_of_the_label_set() -> None:
    q = torch.tensor([[2.0, 0.5, -1.0, 3.0]])
    legal = torch.tensor([[True, True, True, False]])
    one = torch.tensor([[True, False, False, False]])
    both = torch.tensor([[True, True, False, False]])
    p = torch.softmax(q[0, :3], dim=0)
    assert fy_loss(q, legal, one).item() == pytest.approx(-np.log(p[0].item()), rel=1e-5)  # float32
    assert fy_loss(q, legal, both).item() == pytest.approx(
        -np.log(p[:2].sum().item()), rel=1e-5
    )  # float32
    # an illegal label choice does not count, however high its score
    assert fy_loss(q, legal, one | torch.tensor([[False, False, False, True]])).item() == (
        pytest.approx(fy_loss(q, legal, one).item())
    )
    # a step of gradient descent raises the label's probability
    q2 = q.clone().requires_grad_(True)
    fy_loss(q2, legal, one).backward()
    after = torch.softmax((q2 - 0.1 * q2.grad)[0, :3], dim=0)
    assert after[0] > p[0]


def test_aggregate_keeps_the_newest_rows() -> None:
    agg = Aggregate(cap=5)
    agg.add({"me": np.arange(3)[:, None], "label": np.ones((3, 2), bool)})
    agg.add({"me": np.arange(3, 7)[:, None], "label": np.zeros((4, 2), bool)})
    assert len(agg) == 5 and agg.data["me"][:, 0].tolist() == [2, 3, 4, 5, 6]


def _spec(model: str = "") -> dict:
    return {
        "kind": "labels",
        "env": SMALL.to_dict(),
        "seeds": [11, 12],
        "model": model,
        "expert": "oracle",
    }


def test_label_jobs_are_identical_on_every_backend(tmp_path) -> None:
    """The same label jobs (the backends' own ``execute``, kind ``labels``) in this process,
    in a process pool and in Ray give the same rows bit for bit (and the expert-flown and
    network-flown jobs differ)."""
    from ceda.agents.checkpoint import save_checkpoint
    from ceda.agents.set_policy import set_payload
    from ceda.experiments.backends import LocalBackend, RayBackend, SerialBackend

    torch.manual_seed(0)
    model = tmp_path / "net.pt"
    save_checkpoint(model, set_payload(SetQNetwork(mix=False), {"decide_every": 10}))
    specs = [_spec(), _spec(str(model))]
    serial = [o.result for o in SerialBackend().run(specs)]
    assert serial[0]["rows"]["me"].shape == labels_job(specs[0])["rows"]["me"].shape
    pool = LocalBackend(2)
    try:
        local = sorted(pool.run(specs), key=lambda o: o.index)
    finally:
        pool.close()
    runs = {"local": [o.result for o in local]}
    try:
        import ray  # noqa: F401
    except ImportError:
        ray_backend = None
    else:
        ray_backend = RayBackend(None, 2)
    if ray_backend is not None:
        try:
            runs["ray"] = [o.result for o in sorted(ray_backend.run(specs), key=lambda o: o.index)]
        finally:
            ray_backend.close()
    for name, results in runs.items():
        for a, b in zip(serial, results, strict=True):
            assert b is not None, name
            assert a["records"] == b["records"], name
            for k in a["rows"]:
                assert np.array_equal(a["rows"][k], b["rows"][k]), (name, k)
    assert serial[0]["records"] != serial[1]["records"]


def test_the_expert_flies_its_own_episodes() -> None:
    """With no network the oracle flies: the records are the oracle's own under
    ``run_episodes`` on the same seeds."""
    from ceda.experiments.evaluate import run_episodes

    got = labelled_episodes(SMALL, [21, 22], None)
    ref = run_episodes(resolve_policy("oracle", SMALL), SMALL, 2, seed=21, num_envs=2)
    for a, b in zip(got["records"], ref, strict=True):
        assert a["eta"] == b["eta"] and a["delivered"] == b["delivered"]


def _tiny(**over) -> ImitationConfig:
    kw = dict(
        rounds=2,
        jobs_per_round=2,
        episodes_per_job=1,
        epochs=1,
        max_updates=4,
        batch_size=32,
        eval_episodes=1,
        valid_random=0,
        workers=1,
        p_hard=0.0,
        p_paper=1.0,
    )
    return ImitationConfig(**(kw | over))


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(tmp_path) -> None:
    whole = train_imitation(_tiny(), tmp_path / "whole")
    train_imitation(_tiny(rounds=1), tmp_path / "cut")
    cut = train_imitation(_tiny(), tmp_path / "cut", resume=True)
    assert (whole.rounds_done, whole.rows, whole.updates) == (
        cut.rounds_done,
        cut.rows,
        cut.updates,
    )
    a = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = (tmp_path / "cut" / "rounds.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]
    assert (tmp_path / "cut" / "best.pt").is_file()


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("expert", "genius", "expert = 'genius' is unknown"),
        ("expert_share", 1.5, "expert_share = 1.5 is out of range [0, 1]"),
        ("max_patients", 65, "max_patients = 65 is out of range [1, 64]"),
        ("rounds", 0, "rounds = 0 is out of range [1, inf)"),
        ("minutes", float("nan"), "minutes = nan must be a finite number"),
    ],
)
def test_bad_config_is_refused_by_name(field, value, words) -> None:
    with pytest.raises(ConfigError, match=re.escape(words)):
        ImitationConfig(**{field: value})


def test_cli_refuses_bad_input_in_one_line(tmp_path) -> None:
    from ceda.cli.main import app

    runner = CliRunner()
    r = runner.invoke(app, ["train-imitate", "--out", str(tmp_path / "r"), "--expert", "x"])
    assert r.exit_code == 2 and "expert = 'x' is unknown" in r.output
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["train-imitate", "--out", str(tmp_path / "r"), "--resume"])
    assert r.exit_code == 2 and "cannot resume" in r.output
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    r = runner.invoke(app, ["train-imitate", "--out", str(tmp_path / "r"), "--init", str(bad)])
    assert r.exit_code == 2 and "is not a checkpoint" in r.output
    assert not (tmp_path / "r").exists()  # nothing made for a refused run


def test_ctrl_c_says_how_to_resume(tmp_path, monkeypatch) -> None:
    """Interrupted after a checkpoint: the resume command; before one: nothing to resume."""
    import ceda.agents.imitation as imitation
    from ceda.cli.main import app

    def stop(cfg, out, resume=False, quiet=True):
        raise KeyboardInterrupt

    monkeypatch.setattr(imitation, "train_imitation", stop)
    runner = CliRunner()
    r = runner.invoke(app, ["train-imitate", "--out", str(tmp_path / "a")])
    assert r.exit_code == 130 and "nothing to resume" in r.output
    import json
    from dataclasses import asdict

    run = tmp_path / "b"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    (run / "config.json").write_text(json.dumps(asdict(ImitationConfig())))
    r = runner.invoke(app, ["train-imitate", "--out", str(run), "--resume"])
    assert r.exit_code == 130 and f"--resume --out {run}" in r.output
    r = runner.invoke(app, ["train-imitate", "--out", str(run)])
    assert r.exit_code == 2 and "already holds a run" in r.output
    (run / "config.json").write_text("{not json")
    r = runner.invoke(app, ["train-imitate", "--out", str(run), "--resume"])
    assert r.exit_code == 2 and "is not a run's config" in r.output
    assert "Traceback" not in r.output
