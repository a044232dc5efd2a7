"""Policies: one interface (:class:`Policy`), a registry, heuristics and planners."""

from ceda.policies import heuristics, msa, schedulers, vrp  # noqa: F401  (register the policies)
from ceda.policies.base import Policy, available, make_policy, register

__all__ = ["Policy", "available", "make_policy", "register"]
