"""Exceptions raised by CEDA with messages meant for users."""

from __future__ import annotations


class CedaError(Exception):
    """Base class of every error CEDA raises on purpose."""


class ConfigError(CedaError, ValueError):
    """A configuration value is invalid; the message names the field, value and allowed range."""
