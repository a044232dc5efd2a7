"""The CEDA learner: TD targets, the masked two-drone loss and one gradient update.

``L = mean_batch Σ_i active_i · ℓ(δ^i)``, ``δ^i = y^i − Q_θ(x^i, a^i)`` with ``x^i`` drone
i's cyclic joint input and ``y^i = r^i + γ^k (1 − done^i) Q_target(x'^i, ·)`` — the max
of the target network (paper) or, with Double DQN, the target's value of the online
network's argmax. ``ℓ`` is the square (paper) or the Huber loss.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from ceda.agents.masking import masked
from ceda.agents.network import QNetwork
from ceda.agents.replay import Batch


def joint_inputs(obs: torch.Tensor) -> torch.Tensor:
    """``[b, N, D]`` -> ``[b, N, N·D]``: drone i sees ``[o_i, o_{i+1}, …]`` (cyclic)."""
    n = obs.shape[1]
    order = (torch.arange(n)[:, None] + torch.arange(n)[None, :]) % n
    return obs[:, order, :].flatten(2)


def td_targets(
    online: QNetwork,
    target: QNetwork,
    next_obs: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    discount: torch.Tensor,
    double: bool,
    legal: torch.Tensor | None = None,
) -> torch.Tensor:
    """``y`` of every drone, ``float32[b, N]`` (no gradient). ``legal`` (``bool[b, N, A]``)
    restricts the max (and Double DQN's argmax) to legal next actions."""
    with torch.no_grad():
        x = joint_inputs(next_obs)
        q_next = target(x)
        if legal is not None:
            q_next = masked(q_next, legal)
        if double:
            q_online = online(x)
            if legal is not None:
                q_online = masked(q_online, legal)
            best = q_online.argmax(dim=-1, keepdim=True)
            v = q_next.gather(-1, best).squeeze(-1)
        else:
            v = q_next.max(dim=-1).values
        return reward + discount[:, None] * (1.0 - done.float()) * v


def masked_loss(
    q: torch.Tensor, y: torch.Tensor, active: torch.Tensor, kind: str = "mse"
) -> torch.Tensor:
    """Batch mean of the per-drone losses summed over drones, landed drones left out."""
    huber = kind == "huber"
    per = nn.functional.smooth_l1_loss(q, y, reduction="none") if huber else (y - q) ** 2
    return (per * active.float()).sum(dim=1).mean()


def to_tensors(batch: Batch) -> dict[str, torch.Tensor]:
    done = batch.done | batch.terminal[:, None]
    return {
        "obs": torch.from_numpy(batch.obs),
        "action": torch.from_numpy(batch.action),
        "reward": torch.from_numpy(batch.reward),
        "next_obs": torch.from_numpy(batch.next_obs),
        "done": torch.from_numpy(np.ascontiguousarray(done)),
        "active": torch.from_numpy(batch.active),
        "discount": torch.from_numpy(batch.discount),
    }


def update(
    online: QNetwork,
    target: QNetwork,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    *,
    double: bool = False,
    loss_kind: str = "mse",
    grad_clip: float = 1.0,
    legal_fn: Callable[[torch.Tensor], torch.Tensor | None] | None = None,
) -> dict[str, float]:
    """One Adam step on a sampled batch; returns the logged quantities. ``legal_fn``
    (an action space's ``legal_torch``) restricts the bootstrap to legal next actions."""
    t = to_tensors(batch)
    legal = legal_fn(t["next_obs"]) if legal_fn is not None else None
    y = td_targets(
        online, target, t["next_obs"], t["reward"], t["done"], t["discount"], double, legal
    )
    q_all = online(joint_inputs(t["obs"]))  # [b, N, A]
    q = q_all.gather(-1, t["action"].unsqueeze(-1)).squeeze(-1)
    loss = masked_loss(q, y, t["active"], loss_kind)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = nn.utils.clip_grad_norm_(online.parameters(), grad_clip)
    optimizer.step()
    return {
        "loss": float(loss.detach()),
        "q_mean": float(q.detach().mean()),
        "grad_norm": float(grad_norm),
    }
