"""The training loop reproduces runs recorded before its last refactor, on any CPU.

``tests/data/train_recorded.json`` holds, for a few tiny runs that between them take every
branch of ``ceda.agents.train.train`` (primitive and target actions, n-step and decision
folding, several worlds, masking, exploration holds, fractional updates per step, Double DQN,
Huber loss, evaluations, a step budget, an interrupted-and-resumed run), the episode and
evaluation CSVs without their timing columns, the counters and the target copies;
``tests/data/train_recorded.pt`` holds the final online, target and Adam tensors.

What is compared exactly, and what within a tolerance, and why:

- Every decision and everything the world computes compares **exactly**: counters, target
  copies, env steps, rewards, deliveries, metrics, evaluations. The world is NumPy on
  elementwise float arithmetic, bit-identical on every x86 CPU (``tests/test_determinism.py``),
  and the actions come from an argmax that a last-bit difference in Q does not flip here.
- ``loss`` and ``q_mean`` (episode means of what ``ceda.agents.dqn.update`` returns) and the
  network and optimizer tensors pass through torch's float32 matmul, reduction and Adam
  kernels. Their vectorized paths (AVX-512, AVX2, scalar: ``ATEN_CPU_CAPABILITY``) sum in
  different orders, so the last bits move with the CPU (seen: the eighth significant digit on
  an AVX2 machine against an AVX-512 recording). Each of the ≤ 106 updates adds rounding
  of order float32's ε ≈ 1.2e-7 per reduction, and Adam carries it on. Measured between
  torch's scalar and AVX2 paths and an AVX-512 recording: at most 1.4e-6 relative in
  ``q_mean``, 9e-9 in ``loss``, 1.5e-8 absolute in any tensor. ``RTOL = 1e-4`` and
  ``ATOL = 1e-6`` sit ~70× above that, and far below what a one-line change to the loss or
  the target copy moves (the final tensors by 2e-3 to 0.2, the loss by 3e-4 to 1 relative:
  ``test_a_changed_loss_is_caught``, ``test_a_changed_target_copy_is_caught``).

Re-record only on purpose, when a change is meant to alter training:

    python -m tests.test_train_recorded --record
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

import pytest
import torch

from ceda.agents import dqn
from ceda.agents.checkpoint import load_checkpoint
from ceda.agents.config import TrainConfig
from ceda.agents.train import Learner, train
from tests.conftest import quiet_config

RECORDING = Path(__file__).parent / "data" / "train_recorded.json"
TENSORS = RECORDING.with_suffix(".pt")
pytestmark = pytest.mark.float_kernels
TIMING = {"env_steps_per_s", "updates_per_s", "wall_s", "train_wall_s"}
KERNEL_FLOATS = {"loss", "q_mean"}  # through torch's float32 kernels: within RTOL / ATOL
RTOL, ATOL = 1e-4, 1e-6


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


def _flat(prefix: str, state: dict[Any, Any], out: dict[str, torch.Tensor]) -> None:
    for k, v in state.items():
        if isinstance(v, torch.Tensor):
            out[f"{prefix}/{k}"] = v.detach().clone()
        elif isinstance(v, dict):
            _flat(f"{prefix}/{k}", v, out)


def record_run(name: str, out: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """One recorded run: its logs and counters (JSON-able) and its final tensors."""
    cfg, stop_after = RUNS[name]
    if stop_after is None:
        res = train(cfg, out, show_progress=False)
    else:
        train(cfg, out, show_progress=False, stop_after=stop_after)
        res = train(cfg, out, resume=True, show_progress=False)
    ckpt = load_checkpoint(out / "checkpoint.pt")
    counters = {k: v for k, v in ckpt["counters"].items() if k not in ("wall_s", "eval_s")}
    tensors: dict[str, torch.Tensor] = {}
    for part in ("model", "target"):
        _flat(f"{name}/{part}", ckpt[part], tensors)
    _flat(f"{name}/optimizer", ckpt["optimizer"]["state"], tensors)
    doc = {
        "episodes": _rows(out / "episodes.csv"),
        "evaluations": _rows(out / "eval.csv"),
        "target_copies": res.target_copies,
        "counters": counters,
    }
    return doc, tensors


def _close(got: str, want: str) -> bool:
    if got == want:
        return True
    try:
        g, w = float(got), float(want)
    except ValueError:
        return False
    return math.isclose(g, w, rel_tol=RTOL, abs_tol=ATOL)


def differences(
    got: dict[str, Any],
    want: dict[str, Any],
    got_t: dict[str, torch.Tensor],
    want_t: dict[str, torch.Tensor],
) -> list[str]:
    """Every way a run differs from its recording (empty: it reproduces)."""
    diffs = [k for k in ("counters", "target_copies") if got[k] != want[k]]
    for kind in ("episodes", "evaluations"):
        if len(got[kind]) != len(want[kind]):
            diffs.append(f"{kind}: {len(got[kind])} rows, recorded {len(want[kind])}")
            continue
        for i, (g, w) in enumerate(zip(got[kind], want[kind], strict=True)):
            for k in sorted(set(g) | set(w)):
                gv, wv = g.get(k), w.get(k)
                same = _close(gv, wv) if k in KERNEL_FLOATS and gv and wv else gv == wv
                if not same:
                    diffs.append(f"{kind} row {i} {k}: got {gv}, recorded {wv}")
    if set(got_t) != set(want_t):
        diffs.append(f"tensors: got {sorted(set(got_t) ^ set(want_t))} only on one side")
    for k in sorted(set(got_t) & set(want_t)):
        g, w = got_t[k], want_t[k]
        if g.shape != w.shape or g.dtype != w.dtype:
            diffs.append(f"{k}: {tuple(g.shape)} {g.dtype}, recorded {tuple(w.shape)} {w.dtype}")
        elif not torch.allclose(g.double(), w.double(), rtol=RTOL, atol=ATOL):
            worst = float((g.double() - w.double()).abs().max())
            diffs.append(f"{k}: max |difference| {worst:.3g} beyond rtol {RTOL}, atol {ATOL}")
    return diffs


def _recorded(name: str) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    recorded = json.loads(RECORDING.read_text())
    if recorded["torch"] != torch.__version__:
        pytest.skip(f"recorded with torch {recorded['torch']}, running {torch.__version__}")
    tensors = torch.load(TENSORS, weights_only=True)
    return recorded["runs"][name], {k: v for k, v in tensors.items() if k.startswith(name + "/")}


@pytest.mark.parametrize("name", list(RUNS))
def test_training_reproduces_the_recorded_run(name, tmp_path):
    want, want_t = _recorded(name)
    got, got_t = record_run(name, tmp_path / name)
    diffs = differences(got, want, got_t, want_t)
    assert not diffs, "differs from the recording:\n" + "\n".join(diffs[:20])


def test_a_changed_loss_is_caught(tmp_path, monkeypatch):
    """A one-line change to the loss (Huber where the run asks for the squared error, as
    ``huber = True`` in ``masked_loss`` would do) fails the comparison, tensors included."""
    want, want_t = _recorded("primitive_paper")
    original = dqn.masked_loss

    def huber_always(q, y, active, kind="mse"):
        return original(q, y, active, "huber")

    monkeypatch.setattr(dqn, "masked_loss", huber_always)
    got, got_t = record_run("primitive_paper", tmp_path / "run")
    diffs = differences(got, want, got_t, want_t)
    assert any("/model/" in d for d in diffs) and any(" loss:" in d for d in diffs), diffs


def test_a_changed_target_copy_is_caught(tmp_path, monkeypatch):
    """A one-line change to the target copy (a half-way Polyak average instead of the hard
    copy) fails the comparison on the target tensors."""
    want, want_t = _recorded("primitive_paper")

    def late(self):
        with torch.no_grad():
            for t, o in zip(self.target.parameters(), self.online.parameters(), strict=True):
                t.mul_(0.5).add_(o, alpha=0.5)

    monkeypatch.setattr(Learner, "sync_target", late)
    got, got_t = record_run("primitive_paper", tmp_path / "run")
    diffs = differences(got, want, got_t, want_t)
    assert any("/target/" in d for d in diffs), diffs


def _record() -> None:
    import io
    import tempfile

    from ceda.config import write_bytes_atomic, write_text_atomic

    runs: dict[str, Any] = {}
    tensors: dict[str, torch.Tensor] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in RUNS:
            runs[name], t = record_run(name, Path(tmp) / name)
            tensors.update(t)
    write_text_atomic(
        RECORDING, json.dumps({"torch": torch.__version__, "runs": runs}, indent=1) + "\n"
    )
    buf = io.BytesIO()
    torch.save(tensors, buf)
    write_bytes_atomic(TENSORS, buf.getvalue())
    print(f"recorded {len(runs)} runs in {RECORDING} and {TENSORS}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--record", action="store_true", help="overwrite the recording")
    if parser.parse_args().record:
        _record()
