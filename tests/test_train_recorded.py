"""The training loop reproduces runs recorded before its last refactor, bit for bit.

``tests/data/train_recorded.json`` holds, for a few tiny runs that between them take every
branch of ``ceda.agents.train.train`` (primitive and target actions, n-step and decision
folding, several worlds, masking, exploration holds, fractional updates per step, Double DQN,
Huber loss, evaluations, a step budget, an interrupted-and-resumed run), the episode and
evaluation CSVs without their timing columns and a digest of the final networks and
optimizer. Re-record it only on purpose, when a change is meant to alter training:

    python -m tests.test_train_recorded --record
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
from pathlib import Path
from typing import Any

import pytest
import torch

from ceda.agents.checkpoint import load_checkpoint
from ceda.agents.config import TrainConfig
from ceda.agents.train import train
from tests.conftest import quiet_config

RECORDING = Path(__file__).parent / "data" / "train_recorded.json"
TIMING = {"env_steps_per_s", "updates_per_s", "wall_s", "train_wall_s"}


def _env(**over: Any) -> dict[str, Any]:
    # default start cells (off the landing zones): drones must fly before LAND ends them
    base = dict(
        num_patients=2, n_init=2, horizon=14, num_obstacles=4, spawn_interval=5, start_cells=None
    )
    return quiet_config(**{**base, **over}).to_dict()


def _cfg(**over: Any) -> TrainConfig:
    base: dict[str, Any] = dict(
        episodes=6,
        batch_size=8,
        learning_starts=8,
        buffer_size=300,
        hidden=[16],
        eval_every=3,
        eval_episodes=2,
        checkpoint_every=2,
        target_update_episodes=2,
        env=_env(),
    )
    return TrainConfig.from_dict({**base, **over})


# name -> (config, stop_after of a first call, or None for one uninterrupted call)
RUNS: dict[str, tuple[TrainConfig, int | None]] = {
    "primitive_paper": (_cfg(), None),
    "primitive_tricks": (
        _cfg(
            num_envs=3,
            n_step=3,
            mask_actions=True,
            explore_hold=3.0,
            double_dqn=True,
            loss="huber",
            updates_per_step=0.5,
            lr_schedule="cosine",
            dueling=True,
            mask_landed=False,
        ),
        None,
    ),
    "targets": (
        _cfg(
            action_space="targets",
            num_envs=2,
            decide_every=4,
            explore_hold=2.0,
            episodes=5,
            env=_env(horizon=20),
        ),
        None,
    ),
    "step_budget": (_cfg(num_envs=2, episodes=50, max_env_steps=60, eval_every=0), None),
    "resumed": (_cfg(num_envs=2, episodes=7), 3),
}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]


def _digest(state: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for k in sorted(state, key=str):
        v, key = state[k], str(k)
        if isinstance(v, torch.Tensor):
            h.update(key.encode() + v.contiguous().numpy().tobytes())
        elif isinstance(v, dict):
            h.update(key.encode() + _digest(v).encode())
        else:
            h.update(key.encode() + json.dumps(v, sort_keys=True, default=str).encode())
    return h.hexdigest()


def record_run(name: str, out: Path) -> dict[str, Any]:
    cfg, stop_after = RUNS[name]
    if stop_after is None:
        res = train(cfg, out, show_progress=False)
    else:
        train(cfg, out, show_progress=False, stop_after=stop_after)
        res = train(cfg, out, resume=True, show_progress=False)
    ckpt = load_checkpoint(out / "checkpoint.pt")
    counters = {k: v for k, v in ckpt["counters"].items() if k not in ("wall_s", "eval_s")}
    return {
        "episodes": _rows(out / "episodes.csv"),
        "evaluations": _rows(out / "eval.csv"),
        "target_copies": res.target_copies,
        "counters": counters,
        "model": _digest(ckpt["model"]),
        "target": _digest(ckpt["target"]),
        "optimizer": _digest(ckpt["optimizer"]["state"]),
    }


@pytest.mark.parametrize("name", list(RUNS))
def test_training_reproduces_the_recorded_run(name, tmp_path):
    recorded = json.loads(RECORDING.read_text())
    if recorded["torch"] != torch.__version__:
        pytest.skip(f"recorded with torch {recorded['torch']}, running {torch.__version__}")
    want = recorded["runs"][name]
    got = record_run(name, tmp_path / name)
    assert got["counters"] == want["counters"]
    assert got["target_copies"] == want["target_copies"]
    for kind in ("episodes", "evaluations"):
        assert len(got[kind]) == len(want[kind]), kind
        for i, (g, w) in enumerate(zip(got[kind], want[kind], strict=True)):
            diff = {k: (g.get(k), w[k]) for k in w if g.get(k) != w[k]}
            assert not diff, f"{kind} row {i} differs (got, recorded): {diff}"
    for part in ("model", "target", "optimizer"):
        assert got[part] == want[part], f"the final {part} differs from the recording"


def _record() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        runs = {name: record_run(name, Path(tmp) / name) for name in RUNS}
    from ceda.config import write_text_atomic

    write_text_atomic(
        RECORDING, json.dumps({"torch": torch.__version__, "runs": runs}, indent=1) + "\n"
    )
    print(f"recorded {len(runs)} runs in {RECORDING}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--record", action="store_true", help="overwrite the recording")
    if parser.parse_args().record:
        _record()
