"""Grid planning shared by the environment (hazard placement) and the planners."""

from ceda.planning.grid import UNREACHABLE, GridGraph

__all__ = ["UNREACHABLE", "GridGraph"]
