"""Which parameters each node owns, and which can change while it runs.

The plant owns every model key of config/hiflpc.yaml and the sync grid (`controller.period_s`,
the period the plant integrates and asks for commands in); the controller owns the other
`controller.*` keys. What needs a restart is the Simulator's to say (core.model.needs_restart).
"""
from __future__ import annotations

from ..core.config import Config
from ..core.model import needs_restart

SYNC_KEY = "controller.period_s"  # the plant's integration/sync grid (the plant owns it)


def plant_keys(cfg: Config) -> list[str]:
    """Config keys the plant declares: everything but the controller's, plus the sync grid."""
    return [k for k in cfg if not k.startswith("controller.") or k == SYNC_KEY]


def controller_keys(cfg: Config) -> list[str]:
    return [k for k in cfg if k.startswith("controller.") and k != SYNC_KEY]


def plant_restart_only(key: str) -> bool:
    """A plant key that can only be set at start-up."""
    return needs_restart(key)
