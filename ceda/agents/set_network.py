"""A Q-network over token sets: one set of weights for every M, N and map (issue 16).

Each token kind (the drone itself, patients, staging cells, partners; see
:mod:`ceda.agents.tokens`) is embedded by its own MLP to ``d`` features. Patient and
stage tokens then attend over all choice and partner tokens (one pre-norm transformer
block, padding masked), so each knows what else is waiting and where the partners are;
the drone's own embedding attends over the same set for a context vector. A choice
token's Q is an MLP of ``[token, me, context]``; "hold" and "land" come from an MLP of
``[me, context]``. So Q of patient j moves with patient j (permutation-equivariant over
patients and stages), does not depend on the partners' order, and any number of patients,
stages and partners fits the same weights.

Output order per drone, as :class:`~ceda.agents.positions.PositionActions`: ``M`` patients,
hold, ``K`` stages (the last one "follow the plan" in a ``plan`` network), land.
"""

from __future__ import annotations

import torch
from torch import nn

from ceda.agents.tokens import F_ME, F_PARTNER, F_PATIENT, F_STAGE


def _mlp(i: int, d: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, d), nn.ReLU(), nn.Linear(d, o))


class SetQNetwork(nn.Module):
    def __init__(self, d: int = 64, heads: int = 4, mix: bool = True, plan: bool = False) -> None:
        """``mix``: the transformer block among tokens (without it, each choice token
        sees the others only through the drone's pooled context: DeepSets-like);
        ``plan``: the last stage token is the planner's target ("follow the plan",
        :class:`~ceda.agents.positions.PositionActions`), marked by a kind code of its own."""
        super().__init__()
        self.d, self.heads, self.mix, self.plan = d, heads, mix, plan
        self.me = _mlp(F_ME, d, d)
        self.patient = _mlp(F_PATIENT, d, d)
        self.stage = _mlp(F_STAGE, d, d)
        self.partner = _mlp(F_PARTNER, d, d)
        # type codes: patient, stage, partner (and the plan token)
        self.kind = nn.Parameter(torch.zeros(4 if plan else 3, d))
        self.norm1 = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(d)
        self.ff = _mlp(d, 2 * d, d)
        self.pool = nn.MultiheadAttention(d, heads, batch_first=True)
        self.q_choice = _mlp(3 * d, d, 1)
        self.q_fixed = _mlp(2 * d, d, 2)  # hold, land

    def forward(
        self,
        me: torch.Tensor,
        patients: torch.Tensor,
        patient_mask: torch.Tensor,
        stages: torch.Tensor,
        partners: torch.Tensor,
        partner_mask: torch.Tensor,
    ) -> torch.Tensor:
        """Shapes ``[..., F]`` / ``[..., T, F]`` with any leading dims; returns Q
        ``[..., M + K + 2]``."""
        lead = me.shape[:-1]
        m, k, p = patients.shape[-2], stages.shape[-2], partners.shape[-2]
        flat = lead.numel() if len(lead) else 1
        e_me = self.me(me.reshape(flat, me.shape[-1]))
        stage_kind = self.kind[1].expand(k, -1)
        if self.plan:
            stage_kind = torch.cat([stage_kind[:-1], self.kind[3:4]], dim=0)
        toks = torch.cat(
            [
                self.patient(patients.reshape(flat, m, patients.shape[-1])) + self.kind[0],
                self.stage(stages.reshape(flat, k, stages.shape[-1])) + stage_kind,
                self.partner(partners.reshape(flat, p, partners.shape[-1])) + self.kind[2],
            ],
            dim=1,
        )
        valid = torch.cat(
            [
                patient_mask.reshape(flat, m),
                torch.ones(flat, k, dtype=torch.bool),
                partner_mask.reshape(flat, p),
            ],
            dim=1,
        )
        pad = ~valid
        if self.mix:
            x = self.norm1(toks)
            a, _ = self.attn(x, x, x, key_padding_mask=pad, need_weights=False)
            toks = toks + a
            toks = toks + self.ff(self.norm2(toks))
        ctx, _ = self.pool(e_me[:, None], toks, toks, key_padding_mask=pad, need_weights=False)
        ctx = ctx[:, 0]
        choice = toks[:, : m + k]
        both = torch.cat([e_me, ctx], dim=-1)
        q_tok = self.q_choice(
            torch.cat([choice, both[:, None].expand(-1, m + k, -1)], dim=-1)
        ).squeeze(-1)
        q_fix = self.q_fixed(both)
        q = torch.cat([q_tok[:, :m], q_fix[:, :1], q_tok[:, m:], q_fix[:, 1:]], dim=-1)
        return q.reshape(*lead, m + k + 2)
