"""The batched path follower against the per-world one it replaced, action for action.

The reference (:mod:`ceda.policies.follower_reference`, frozen) is the smart baselines
and the target executor as they were before issue 16 (part 4): one world at a time in
Python, each world's fields in a :class:`CostField` rebuilt when its hazards move, the
give-way, hovering and separation rules as loops over drones. The batched
:class:`~ceda.policies.follower.BatchedFollower` behind ``SmartScheduler`` and
``TargetActions`` must choose the same move for every drone of every world at every step,
on the same states: both run side by side on one world that steps with the moves, worlds
restart at different times, and the corners are counted so a test fails if its worlds
stop reaching them (give-way, separation, stepping off the zone, battery and horizon
returns, "land" flown as "wait", failed moves).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import dijkstra

from ceda import EnvConfig
from ceda.agents.actions import DecisionClock, TargetActions
from ceda.env import VecDroneDeliveryEnv
from ceda.env.types import Action, PatientStatus
from ceda.planning.hazard import energy_field, step_field
from ceda.policies import follower_reference as reference
from ceda.policies import make_policy
from ceda.policies.follower import BatchedFollower, dial, dial_buckets
from ceda.policies.follower_reference import RefSmartScheduler, RefTargetActions
from ceda.policies.schedulers import SmartScheduler
from tests.conftest import clear_patients, place_patient, quiet_config, set_drones, set_zone

LAND = int(Action.LAND)

# ---------------------------------------------------------------------------- side by side


def pair(kind: str, env: VecDroneDeliveryEnv):
    """(reference, batched) controllers, each ``act(obs) -> moves`` and ``reset(worlds)``."""
    if kind.startswith("smart_") or kind in ("slf", "pds"):
        rule = kind.removeprefix("smart_")
        return RefSmartScheduler(rule), make_policy(kind)
    return RefTargetActions(env.layout), TargetActions(env.layout)


def run_side_by_side(cfg: EnvConfig, b: int, kind: str, steps: int, seed: int = 0) -> Counter:
    """Step one env with the batched moves, checking the reference's every step; returns
    what the world did (failed and blocked moves, drone collisions, restarts)."""
    env = VecDroneDeliveryEnv(b, cfg, seed=[seed + i for i in range(b)], autoreset=False)
    ref, new = pair(kind, env)
    ref.reset(env)
    new.reset(env)
    rng = np.random.default_rng(seed + 99)
    clock = DecisionClock(7)
    world = Counter()
    obs, next_seed = env.observations, seed + b
    for step in range(steps):
        if isinstance(new, TargetActions):
            legal = new.legal(obs)
            if kind == "targets_raw":  # any choice in range, inactive slots included
                choice = rng.integers(0, new.n, legal.shape[:2])
            else:  # legal choices held between events, as the trainer makes them
                fresh = np.where(legal, rng.random(legal.shape), -1.0).argmax(-1)
                choice = clock.hold(clock.due(legal), fresh)
            want, got = ref.to_moves(choice, env), new.to_moves(choice, env)
        else:
            want, got = ref.act(obs, env), new.act(obs, env)
        np.testing.assert_array_equal(got, want, err_msg=f"{kind} step {step}")
        np.testing.assert_array_equal(new._returning, ref._returning)
        before = env.state.pos.copy()
        moving = ~env.state.landed & (got < LAND)
        res = env.step(got)
        world["still"] += int((moving & (env.state.pos == before).all(-1)).sum())
        world["collisions"] += int(env.state.drone_collisions.sum())
        obs = res.obs
        done = np.flatnonzero(res.info["episode_done"])
        if len(done):  # restart them, each with its own next seed, as run_episodes does
            world["restarts"] += len(done)
            seeds = list(range(next_seed, next_seed + len(done)))
            next_seed += len(done)
            obs = env.reset_worlds(done, seeds)
            ref.reset(env, done)
            new.reset(env, done)
            clock.reset(done)
    return world


SMALL = dict(
    width=12, height=12, num_obstacles=14, landing_zones=((0, 0), (11, 11)),
    num_patients=4, n_init=2, spawn_interval=15, horizon=120,
)  # fmt: skip
CORNERS4 = ((0, 0), (11, 11), (0, 11), (11, 0))
CONFIGS = {
    "baseline": (EnvConfig(horizon=120), 16),
    "baseline_b1": (EnvConfig(horizon=150), 1),
    "small": (EnvConfig(**SMALL), 16),
    "n1": (EnvConfig(**{**SMALL, "num_drones": 1, "landing_zones": ((0, 0),)}), 8),
    "n4_high_pfail": (
        EnvConfig(
            **{
                **SMALL,
                "num_drones": 4,
                "landing_zones": CORNERS4,
                "p_fail": 0.8,
                "p_wind": 0.5,
                "num_signal_zones": 3,
                "signal_radius": 3,
            }
        ),
        16,
    ),
    "low_battery": (EnvConfig(**{**SMALL, "initial_battery": 0.06, "horizon": 200}), 16),
    "n8_m32": (
        EnvConfig(
            width=16,
            height=16,
            num_obstacles=20,
            num_drones=8,
            num_patients=32,
            n_init=8,
            spawn_interval=4,
            horizon=90,
            landing_zones=tuple((x, y) for x in (0, 15) for y in (0, 5, 10, 15)),
        ),
        8,
    ),
}
KINDS = ("smart_edf", "smart_nnpw", "targets", "targets_raw")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_batched_follower_moves_every_drone_as_the_per_world_one(name, kind):
    cfg, b = CONFIGS[name]
    steps = 150 if b > 1 else 300
    world = run_side_by_side(cfg, b, kind, steps, seed=3)
    if name != "baseline":  # short episodes: worlds restart at different times
        assert world["restarts"] > 0
    if kind.startswith("targets"):
        assert world["collisions"] == 0  # the separation rule holds
    if name == "n4_high_pfail":
        assert world["still"] > 50  # moves did fail


@pytest.mark.parametrize("rule", ["slf", "pds"])
def test_the_other_rules_claim_as_before(rule):
    run_side_by_side(EnvConfig(**{**SMALL, "num_drones": 3, "landing_zones": CORNERS4[:3]}),
                     8, rule, 120, seed=5)  # fmt: skip


def test_the_side_by_side_runs_reach_every_corner(monkeypatch):
    monkeypatch.setattr(reference, "COUNT", True)
    hits = reference.CORNERS
    hits.clear()
    run_side_by_side(CONFIGS["low_battery"][0], 8, "targets", 160, seed=1)
    run_side_by_side(CONFIGS["n4_high_pfail"][0], 8, "targets_raw", 100, seed=2)
    run_side_by_side(CONFIGS["n4_high_pfail"][0], 8, "smart_edf", 100, seed=2)
    run_side_by_side(EnvConfig(**{**SMALL, "horizon": 40}), 8, "smart_nnpw", 60, seed=4)
    run_side_by_side(CONFIGS["n4_high_pfail"][0], 8, "smart_nnpw", 100, seed=3)
    crowded = {**SMALL, "num_drones": 4, "landing_zones": CORNERS4, "num_patients": 24}
    crowded.update(n_init=4, spawn_interval=3, horizon=80)  # patients spawn under drones
    run_side_by_side(EnvConfig(**crowded), 8, "smart_nnpw", 80, seed=0)
    for corner in ("give_way", "separate", "step_off", "return_battery", "return_late",
                   "land_waits", "step_off_calm", "give_way_hazard"):  # fmt: skip
        assert hits[corner] > 0, corner


@st.composite
def worlds(draw):
    n = draw(st.integers(1, 8))
    m = draw(st.integers(4, 32))
    size = draw(st.integers(max(6, int((3 * (n + m)) ** 0.5) + 1), 14))
    cells = [(x, y) for x in range(size) for y in range(size)]
    picks = draw(st.lists(st.integers(0, len(cells) - 1), min_size=n, max_size=n, unique=True))
    return EnvConfig(
        width=size, height=size, num_drones=n, num_patients=m,
        landing_zones=tuple(cells[k] for k in picks),
        num_obstacles=draw(st.integers(0, size * size // 6)),
        n_init=draw(st.integers(0, min(m, 6))), spawn_interval=draw(st.integers(2, 20)),
        horizon=draw(st.integers(20, 90)), initial_battery=draw(st.floats(0.02, 1.0)),
        p_fail=draw(st.floats(0.0, 1.0)), p_wind=draw(st.floats(0.0, 1.0)),
        num_wind_zones=draw(st.integers(0, 3)), num_signal_zones=draw(st.integers(0, 3)),
        drain_base=draw(st.sampled_from([0.0, 0.1, 0.5])), hazard_refresh=draw(st.integers(1, 30)),
        randomize_map=draw(st.booleans()),
    )  # fmt: skip


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cfg=worlds(), kind=st.sampled_from((*KINDS, "slf")), seed=st.integers(0, 2**20))
def test_random_worlds_move_as_before(cfg, kind, seed):
    run_side_by_side(cfg, 3, kind, 40, seed=seed)


# ---------------------------------------------------------------------------- hand-set


def test_hand_set_patients_hazards_and_batteries_are_followed_at_once():
    # the follower's caches key on what the world holds now: a patient moved, a hazard
    # painted or a battery drained by hand changes the very next move, as it did before
    env = VecDroneDeliveryEnv(2, quiet_config(num_patients=3), seed=0, autoreset=False)
    clear_patients(env)
    ref, new = RefSmartScheduler("edf"), SmartScheduler("edf")
    ref.reset(env)
    new.reset(env)

    def check() -> np.ndarray:
        want, got = ref.act(env.observations, env), new.act(env.observations, env)
        np.testing.assert_array_equal(got, want)
        return got

    place_patient(env, 0, 6, 2)
    set_drones(env, (3, 3), (8, 8))
    first = check()
    place_patient(env, 0, 3, 7)  # same slot, new cell: the old field must not be read
    assert (check() != first).any()
    for x in range(2, 9):
        set_zone(env, "wind", x, 5)  # a wall of wind between the drones and the patient
    check()
    env.state.battery[0] = 0.5  # both drones must head home now
    moves = check()
    assert new._returning[0].all() and moves.shape == (2, 2)


def test_land_waits_while_patients_are_pending_and_landed_drones_get_moves_too():
    env = VecDroneDeliveryEnv(1, quiet_config(), seed=0, autoreset=False)
    clear_patients(env)
    ref, new = RefTargetActions(env.layout), TargetActions(env.layout)
    ref.reset(env)
    new.reset(env)
    land = np.array([[new.land, new.land]])
    for _ in range(3):  # patients still to come: "land" hovers by the zone
        want, got = ref.to_moves(land, env), new.to_moves(land, env)
        np.testing.assert_array_equal(got, want)
        assert (got < LAND).all()
        env.step(got)
    env.state.status[0] = PatientStatus.EXPIRED
    env.state.landed[0, 0] = True  # one drone down: its (ignored) move still matches
    for _ in range(3):
        want, got = ref.to_moves(land, env), new.to_moves(land, env)
        np.testing.assert_array_equal(got, want)
        if env.step(got).terminated[0]:
            break
    assert env.state.landed[0].all()


def test_csr_layout_and_hover_table_match_the_per_world_objects():
    cfg = EnvConfig(width=14, height=14, num_obstacles=30, drain_base=0.0, p_fail=0.7)
    env = VecDroneDeliveryEnv(2, cfg, seed=1, autoreset=False)
    f = BatchedFollower()
    f.sync(env)
    p, h, w = cfg.view_radius, cfg.height, cfg.width
    for e in range(2):
        wind = env.state.wind[e, p : p + h, p : p + w]
        signal = env.state.signal[e, p : p + h, p : p + w]
        g = env.graphs[e]
        for kind, ref in (
            ("steps", step_field(g, wind, signal, cfg.p_wind, cfg.p_fail)),
            ("energy", energy_field(g, wind, signal, cfg.p_wind, cfg.p_fail, 0.0, cfg.drain_wind)),
        ):
            mine = f._matrix(e, kind)
            for part in ("data", "indices", "indptr"):  # zero weights included
                np.testing.assert_array_equal(getattr(mine, part), getattr(ref._reverse, part))
        t = f._graphs.tables[f.gidx[e]]
        free = np.flatnonzero(~g.obstacles.reshape(-1))
        for i, z in enumerate(f.zone_cells):
            np.testing.assert_array_equal(
                t.hover[i, free], g.first_moves(free, np.full(len(free), z))
            )


@pytest.mark.parametrize(
    "p_fail,p_wind,drain", [(0.3, 0.2, 0.1), (1.0, 0.9, 0.05), (0.6, 0.0, 2.0)]
)
def test_the_bucket_queue_finds_scipys_floats(p_fail, p_wind, drain):
    # dial() in plain Python (numba compiles the same function) against SciPy's Dijkstra,
    # on both fields of small worlds with many hazards: the same float in every cell
    cfg = EnvConfig(
        width=12, height=12, num_obstacles=20, num_wind_zones=3, num_signal_zones=3,
        p_fail=p_fail, p_wind=p_wind, drain_base=drain, landing_zones=((0, 0), (11, 11)),
        num_patients=4, n_init=2,
    )  # fmt: skip
    env = VecDroneDeliveryEnv(3, cfg, seed=7)
    f = BatchedFollower()
    f.sync(env)
    rng = np.random.default_rng(0)
    for e in range(3):
        free = np.flatnonzero(~env.graphs[e].obstacles.reshape(-1))
        sources = np.sort(rng.choice(free, 3, replace=False))
        for kind in ("steps", "energy"):
            mat = f._matrix(e, kind)
            delta, ring = f._buckets[kind]
            assert delta > 0.0
            want = dijkstra(mat, directed=True, indices=sources)
            got = np.empty_like(want)
            dial(mat.indptr, mat.indices, *f._costs(e, kind), sources, got, delta, ring)
            assert got.tobytes() == want.tobytes()
            assert np.isfinite(got[:, free]).all()


def test_the_bucket_queue_steps_aside_where_an_edge_may_weigh_nothing():
    assert dial_buckets(0.0, 1.0) == (0.0, 0)  # drain_base = 0: SciPy's Dijkstra then
    assert dial_buckets(1.0, 2.29) == (1.0, 6)
    assert dial_buckets(0.1, 0.55)[0] == 0.0625  # a power of two, exact bucket bounds


def test_a_follower_moved_to_a_world_with_other_rules_starts_over():
    # the same shapes, dearer moves: the weights and the battery rule's bounds must follow
    # the new config, not the one the follower first saw (with the calm world's bounds,
    # the drone caught in the storm would be "certainly" fine)
    calm = quiet_config(p_fail=0.0, p_wind=0.0)
    rough = calm.replace(p_fail=0.95, p_wind=0.95)
    f = BatchedFollower()
    for cfg in (calm, rough):
        env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
        set_drones(env, (0, 3), (9, 6))
        for x, y in ((0, 3), (0, 4), (1, 3), (0, 2)):
            set_zone(env, "wind", x, y)
            set_zone(env, "signal", x, y)
        env.state.battery[0] = (3.5, 3.5)
        f.sync(env)
        here = env.state.pos[..., 1] * cfg.width + env.state.pos[..., 0]
        got = f.must_return(env, here, np.ones((1, 2), bool), reference.SAFETY, reference.MARGIN)
        zones = env.zones[:, 1] * cfg.width + env.zones[:, 0]
        home = reference.home_costs(*reference.RefFieldCache().get(env, 0), zones, here[0])
        want = reference.must_return(env, 0, *home, reference.SAFETY, reference.MARGIN)
        np.testing.assert_array_equal(got[0], want)
        assert got[0].tolist() == ([True, False] if cfg is rough else [False, False])
