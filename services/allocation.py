"""Compatibility: ``services.allocation.allocate_bandwidth`` (eq. (15)) lives in :mod:`services.core.allocation`."""
from services.core.allocation import *  # noqa: F401,F403
from services.core.allocation import allocate_bandwidth  # noqa: F401
