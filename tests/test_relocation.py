"""Where idle drones wait (:mod:`ceda.policies.relocation`, issue 25 item 1): the rules,
the matching, its events, the battery reserve, and that ``relocate="none"`` changes
nothing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.policies import available, make_policy
from ceda.policies.relocation import (
    DEFAULT_RELOCATE,
    RELOCATE,
    Relocator,
    hazard_reserve,
    lloyd,
    match,
    wait_costs,
)

VARIANTS = ("smart_edf", "smart_nnpw", "slf", "pds", "vrp", "pyvrp")


def _records(name: str, scenario: str, episodes: int, num_envs: int = 4, **kw) -> list:
    cfg = EnvConfig.scenario(scenario)
    return run_episodes(make_policy(name, **kw), cfg, episodes, seed=1000, num_envs=num_envs)


# ------------------------------------------------------------------ names and settings


def test_every_variant_is_registered_with_the_default_rule():
    for base in VARIANTS:
        p = make_policy(f"{base}+relocate")
        assert p.name == f"{base}+relocate"
        assert p.relocate == DEFAULT_RELOCATE
    assert set(f"{b}+relocate" for b in VARIANTS) <= set(available())


@pytest.mark.parametrize("base", ["smart_nnpw", "pyvrp"])
def test_the_rule_is_selectable_and_named(base):
    for rule in RELOCATE:
        p = make_policy(base, relocate=rule)
        assert p.relocate == rule
        if rule == "none":
            assert p.name == base
        elif rule == DEFAULT_RELOCATE:
            assert p.name == f"{base}+relocate"
        else:
            assert p.name == f"{base}+{rule}"
    assert make_policy(f"{base}+relocate", relocate="stages").name == f"{base}+stages"


@pytest.mark.parametrize("base", ["smart_edf", "vrp", "pyvrp+relocate"])
def test_a_bad_relocate_value_is_refused_by_name(base):
    with pytest.raises(CedaError) as err:
        make_policy(base, relocate="centroid")
    msg = str(err.value)
    assert "'centroid'" in msg and all(rule in msg for rule in RELOCATE)


@pytest.mark.parametrize(
    "name, scenario, episodes",
    [
        ("smart_nnpw", "golden_hour", 3),
        ("smart_edf", "incident_clusters", 2),
        ("pyvrp", "golden_hour", 2),
    ],
)
def test_relocate_none_keeps_the_records_of_the_plain_policy(name, scenario, episodes):
    plain = _records(name, scenario, episodes)
    assert _records(name, scenario, episodes, relocate="none") == plain


# ------------------------------------------------------------------ matching


def test_matching_is_one_drone_per_cell_and_optimal():
    rng = np.random.default_rng(5)
    for d, k in [(3, 3), (2, 5), (4, 3), (3, 4)]:
        for _ in range(20):
            cost = rng.integers(1, 30, size=(d, k)).astype(float)
            cost[rng.random((d, k)) < 0.2] = np.inf
            got = match(cost)
            used = got[got >= 0]
            assert len(set(used.tolist())) == len(used)  # one drone per cell
            # brute force: the most allowed pairs, then the least total cost
            best = (0, 0.0)
            for cols in itertools.permutations(range(max(d, k)), d):
                pairs = [(i, c) for i, c in enumerate(cols) if c < k and np.isfinite(cost[i, c])]
                score = (len(pairs), -sum(cost[i, c] for i, c in pairs))
                best = max(best, score)
            mine = [(i, c) for i, c in enumerate(got) if c >= 0]
            assert all(np.isfinite(cost[i, c]) for i, c in mine)
            assert (len(mine), -sum(cost[i, c] for i, c in mine)) == best


def test_matching_a_hand_made_case():
    # greedy (drone 0 takes its nearest cell 0) would cost 1 + 100; the optimum is 2 + 2
    cost = np.array([[1.0, 2.0], [2.0, 100.0]])
    assert match(cost).tolist() == [1, 0]
    cost = np.array([[1.0, np.inf], [1.0, np.inf], [np.inf, 5.0]])
    got = match(cost)
    assert got[2] == 1 and sorted(got[:2].tolist()) == [-1, 0]
    assert match(np.zeros((0, 3))).tolist() == []


def test_wait_costs_forbid_cells_the_battery_or_the_horizon_cannot_afford():
    go = np.array([[5.0, 40.0]])
    home = np.array([[5.0, 40.0]])
    cost = wait_costs(go, go * 0.1, home, home * 0.1, np.array([9.0]), 0, 800, 1.2, 2.0)
    # 0.5 + 1.2·0.5 + 2 < 9, but 4 + 1.2·4 + 2 > 9
    assert cost[0, 0] == 5.0 and np.isinf(cost[0, 1])
    cost = wait_costs(go, go * 0.0, home, home * 0.0, np.array([99.0]), 740, 800, 1.2, 2.0)
    assert cost[0, 0] == 5.0 and np.isinf(cost[0, 1])  # 740 + 40 + 48 + 2 >= 800


def test_the_hazard_reserve_grows_with_the_hazards():
    base = hazard_reserve(EnvConfig())
    assert base > 0.0
    assert hazard_reserve(EnvConfig.scenario("blackout")) > base
    assert hazard_reserve(EnvConfig(num_wind_zones=0, num_signal_zones=0)) == 0.0


# ------------------------------------------------------------------ the rules


def test_lloyd_finds_two_clusters_and_is_deterministic():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 4, size=(30, 2))
    b = rng.integers(40, 44, size=(30, 2))
    xy = np.concatenate([a, b]).astype(float)
    for metric in ("l1", "l2"):
        c = lloyd(xy, np.ones(len(xy)), 2, metric)
        assert np.array_equal(c, lloyd(xy, np.ones(len(xy)), 2, metric))
        near = sorted(c.tolist())
        assert max(near[0]) <= 4 and min(near[1]) >= 39


def test_the_demand_rule_follows_the_spawned_patients_of_clusters():
    cfg = EnvConfig.scenario("incident_clusters")
    env = VecDroneDeliveryEnv(2, cfg, seed=[1000, 1001], autoreset=False)
    policy = make_policy("smart_nnpw", relocate="demand")
    policy.reset(env)
    reloc = policy._reloc
    assert isinstance(reloc, Relocator)
    start = reloc._centres.copy()  # the uniform prior's k-median: nothing seen yet
    obs = env.observations
    for _ in range(150):
        obs = env.step(policy.act(obs, env)).obs
    policy.act(obs, env)  # the centres are brought up to date first thing
    w = cfg.width
    for e in range(2):
        seen = env.state.status[e] != 0
        cells = env.state.roster.cell[e, seen]  # (x, y)
        assert len(cells) >= 8

        def spread(centres: np.ndarray, cells: np.ndarray = cells) -> float:
            cy, cx = np.divmod(centres, w)
            d = np.abs(cells[:, :1] - cx[None]) + np.abs(cells[:, 1:] - cy[None])
            return float(d.min(axis=1).mean())

        now = spread(reloc._centres[e])
        assert now < spread(start[e])  # the centres moved towards the patients
        assert now <= 2 * cfg.cluster_radius  # and sit among them
        assert not np.array_equal(reloc._centres[e], start[e])


def test_kcentres_and_stages_depend_on_the_map_only():
    cfg = EnvConfig.scenario("wide_area")
    env = VecDroneDeliveryEnv(2, cfg, seed=[1000, 1001], autoreset=False)
    for rule, k in (("kcentres", cfg.num_drones), ("stages", 5)):
        r = Relocator(rule)
        r.reset(env)
        assert r._centres.shape == (2, k)
        assert np.array_equal(r._centres[0], r._centres[1])  # one map, other patients
        assert len(set(r._centres[0].tolist())) == k


# ------------------------------------------------------------------ episodes


@pytest.mark.parametrize(
    "name, scenario", [("smart_nnpw+relocate", "golden_hour"), ("pyvrp+relocate", "golden_hour")]
)
def test_relocation_is_deterministic_and_batch_independent(name, scenario):
    first = _records(name, scenario, 4, num_envs=4)
    assert _records(name, scenario, 4, num_envs=4) == first
    assert _records(name, scenario, 4, num_envs=1) == first


@pytest.mark.parametrize("rule", ["stages", "kcentres", "demand"])
@pytest.mark.parametrize("scenario", ["wide_area", "incident_clusters"])
def test_relocation_adds_no_collision_and_no_empty_battery(rule, scenario):
    plain = _records("smart_nnpw", scenario, 6)
    moved = _records("smart_nnpw", scenario, 6, relocate=rule)

    def collisions(records: list) -> int:
        return sum(r["drone_collisions"] + r["obstacle_collisions"] for r in records)

    def empty(records: list) -> int:
        return sum(min(r["battery"]) <= 0.0 for r in records)

    assert collisions(moved) <= collisions(plain)
    assert empty(moved) == 0
    assert sum(r["invalid_landings"] for r in moved) == 0


def test_wide_area_planner_relocation_runs_no_battery_empty():
    records = _records("pyvrp+relocate", "wide_area", 4)
    assert all(min(r["battery"]) > 0.0 for r in records)
    assert sum(r["drone_collisions"] + r["obstacle_collisions"] for r in records) == 0


@pytest.mark.parametrize("name", ["smart_nnpw+relocate", "vrp+relocate"])
def test_rematching_happens_only_at_events(name):
    cfg = EnvConfig.scenario("golden_hour")
    env = VecDroneDeliveryEnv(3, cfg, seed=[1000, 1001, 1002], autoreset=False)
    policy = make_policy(name)
    policy.reset(env)
    reloc = policy._reloc
    seen: dict[int, bytes] = {}
    matched_at_event = []
    original = reloc.due_world

    def due_world(env, e, idle):  # watch what the matching is decided on
        s = env.state
        event = (
            s.status[e].tobytes()
            + np.asarray(idle).tobytes()
            + s.landed[e].tobytes()
            + s.wind_centres[e].tobytes()
            + s.signal_centres[e].tobytes()
        )
        out = original(env, e, idle)
        if out:
            matched_at_event.append(event != seen.get(e))
        seen[e] = event
        return out

    reloc.due_world = due_world
    obs, steps, done = env.observations, 0, np.zeros(3, bool)
    while not done.all():
        res = env.step(policy.act(obs, env))
        obs, steps = res.obs, steps + int((~done).sum())
        done |= res.info["episode_done"]
    assert matched_at_event and all(matched_at_event)
    assert len(matched_at_event) == reloc.total
    assert reloc.total < steps / 5  # far fewer matchings than decisions


def test_a_waiting_drone_keeps_the_hazard_reserve_on_its_way_home():
    cfg = EnvConfig.scenario("golden_hour")
    env = VecDroneDeliveryEnv(1, cfg, seed=1000, autoreset=False)
    policy = make_policy("smart_nnpw+relocate")
    policy.reset(env)
    obs = env.observations
    for _ in range(300):  # until a drone waits on its cell, away from its zone
        obs = env.step(policy.act(obs, env)).obs
        waiting = np.flatnonzero((policy._reloc.target[0] >= 0) & ~policy._returning[0])
        if len(waiting):
            break
    assert len(waiting)
    d = int(waiting[0])
    f, s = policy._follower, env.state
    here = s.pos[0, :, 1] * cfg.width + s.pos[0, :, 0]
    home = float(f.values("energy", np.array([0]), np.array([d]), here[[d]])[0])
    # enough for the plain battery rule, not with the reserve for a hazard refresh
    s.battery[0, d] = 1.2 * home + 2.0 + 0.5 * hazard_reserve(cfg)
    policy.act(obs, env)
    assert policy._returning[0, d]
