"""Policies: one interface (:class:`Policy`), a registry, heuristics and planners."""

from ceda.policies import heuristics  # noqa: F401  (registers the heuristics)
from ceda.policies.base import Policy, available, make_policy, register

__all__ = ["Policy", "available", "make_policy", "register"]
