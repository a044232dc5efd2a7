"""The "follow the plan" choice: a scheduler's target for each drone as one more token."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ceda.agents.checkpoint import save_checkpoint
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import SetPolicy, set_payload
from ceda.agents.set_train import start_from
from ceda.config import EnvConfig, from_dict, scenario_fields
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.policies.resolve import resolve_policy

PLANNER = "smart_nnpw+relocate"


class AlwaysPlan(SetQNetwork):
    """Scores "follow the plan" (second to last output) above everything."""

    def forward(self, *tokens: torch.Tensor) -> torch.Tensor:
        q = torch.zeros_like(super().forward(*tokens))
        q[..., -2] = 1.0
        return q


def _world(name: str) -> EnvConfig:
    return from_dict(EnvConfig, scenario_fields(name))


@pytest.mark.parametrize("name", ["golden_hour", "incident_clusters"])
def test_always_following_the_plan_flies_like_the_planner(name: str) -> None:
    """Executed by the network's own follower, a fleet that always follows the plan
    scores within 0.03 η of the planner itself (measured: -0.008 / +0.002 on 16
    validation episodes); a plan choice that flew anywhere else (hold, the stages) loses
    far more."""
    world = _world(name)
    always = SetPolicy(AlwaysPlan(mix=False, plan=True), planner=PLANNER)
    ours = run_episodes(always, world, 8, seed=100_000, num_envs=8)
    ref = run_episodes(resolve_policy(PLANNER, world), world, 8, seed=100_000, num_envs=8)
    a, b = np.mean([r["eta"] for r in ours]), np.mean([r["eta"] for r in ref])
    assert a >= b - 0.03, (a, b)
    assert sum(r["drone_collisions"] + r["obstacle_collisions"] for r in ours) == 0


def test_the_plan_token_is_the_planners_target() -> None:
    world = _world("golden_hour")
    from ceda.env.core import VecDroneDeliveryEnv

    env = VecDroneDeliveryEnv(2, world, seed=[3, 4], autoreset=False)
    policy = SetPolicy(AlwaysPlan(mix=False, plan=True), planner=PLANNER)
    policy.reset(env)
    seen = 0
    for _ in range(40):
        choice, decided, t, legal = policy.decide(env)
        space = policy.space
        assert space is not None and legal[..., space.plan].all()
        if t is not None:
            assert t.stages.shape[2] == space.k + 1
            s, w = env.state, world.width
            cell = space.plan_cell
            dx = (cell % w - s.pos[..., 0]) / max(w, world.height)
            assert np.allclose(t.stages[:, :, -1, 0], dx)
            claimed = space.plan_patient >= 0
            # a planned patient is the planner's claim, and partners are told it is taken
            assert (space.plan_patient[claimed] == space.planner._claims[claimed]).all()
            eff = space.effective(choice)
            assert (eff[claimed & (choice == space.plan)] == space.plan_patient[claimed]).all()
            seen += int(claimed.sum())
        env.step(policy.execute(choice, decided, env))
    assert seen > 0


def test_a_plan_network_needs_its_planner_and_back(tmp_path) -> None:
    with pytest.raises(CedaError, match="has plan token"):
        SetPolicy(SetQNetwork(mix=False, plan=True))
    with pytest.raises(CedaError, match="has no plan token"):
        SetPolicy(SetQNetwork(mix=False), planner=PLANNER)
    path = tmp_path / "plan.pt"
    torch.manual_seed(0)
    net = SetQNetwork(mix=False, plan=True)
    save_checkpoint(path, set_payload(net, {"planner": PLANNER, "decide_every": 10}))
    loaded = SetPolicy.from_checkpoint(path)
    assert loaded.planner == PLANNER and loaded.net.plan
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), loaded.net.parameters()))


def test_a_plan_network_starts_from_the_shipped_one() -> None:
    """``widen``: the shipped network's weights, the plan token's kind code a stage's."""
    from ceda.policies.resolve import SHIPPED

    net = SetQNetwork(mix=False, plan=True)
    start_from(net, SHIPPED["ceda"], widen=True)
    assert torch.equal(net.kind[3], net.kind[1])
    with pytest.raises(CedaError, match="does not fit"):
        start_from(SetQNetwork(mix=False, plan=True), SHIPPED["ceda"])
