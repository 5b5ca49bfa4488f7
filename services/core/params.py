"""Parameters of the framework, with the paper's defaults.

Every default comes from the paper's "Simulation Parameters" box (Section IV)
unless marked otherwise; where the paper is silent the choice and its reason
are written here once and in ``docs/decisions.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from protocol.errors import ConfigError

ROI_ORDERS = ("increasing", "decreasing")

PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    # Every extension that measured better (docs/decisions.md, "Beyond the paper"; report.md's profile section).
    "beyond": {"seeker_knowledge": True, "plan_band": 2, "roi_weight_order": "decreasing"},
}
"""``--profile``: parameter overrides on top of a config's params."""


@dataclass(frozen=True)
class Params:
    # --- the paper's parameter box ---
    phi_min: int = 0
    phi_max: int = 100
    phi_obs: int = 50
    phi_u: int = 50
    m: int = 3
    """Path sampling interval of eq. (5)."""
    n_s: int = 3
    """Seeker sensing window (n_s x n_s)."""
    n_h: int = 7
    """Supporter sensing window; 7 for maze30/terrain32, 15 for terrain64."""
    w1: float = 0.4
    w2: float = 0.6
    beta: float = 1.0
    alpha: float = 1000.0
    T: int = 1
    """Transmission period in steps."""
    # --- not stated by the paper (see docs/decisions.md) ---
    lambda1: float = 1.0
    """Lateral edge cost of eqs. (1)-(2). Unstated in the paper: 1 keeps free
    cells (o = 0) at a positive cost so planners prefer fewer steps, and leaves
    costs dominated by occupancy as the paper's Table 1 numbers are."""
    sigma: float = 3.0
    """RoI width of eq. (13), in cells. Unstated in the paper: equal to the
    way-point spacing m, so the Gaussians of consecutive way-points overlap into
    one corridor along the seeker's path."""
    roi_weight_order: str = "increasing"
    """alpha_q = alpha*k ('increasing', the paper's formula) or alpha*(K-k+1)
    ('decreasing', what the paper's prose says). The formula wins by default."""
    b_min_scale: float = 1.0
    """b_min = b_min_scale * eps * B / |R| (the paper: 1)."""
    b0_bits: int | None = None
    """Bits per transmitted cell; None = occupancy bits + 2 x coordinate bits."""
    # --- reliable delivery over faulty links (not in the paper, which assumes none) ---
    ack_timeout: int = 3
    """Steps after which the supporter takes an unacknowledged map-cell message for
    lost and returns its cells to the candidates (MILP only)."""
    request_max_age: int = 3
    """The supporter acts on a seeker's newest path request for up to this many
    steps after it arrived (a lost request leaves it the previous one)."""
    silence_steps: int = 3
    """Steps without any message from the supporter after which a seeker deems it
    silent (it carries on uninformed, and says so in its report)."""
    # --- beyond the paper (off by default: the paper's behaviour; --profile beyond turns on what measured better) ---
    seeker_knowledge: bool = False
    """What the seeker already knows: the supporter counts the n_s x n_s window around
    every position a seeker reported in its path requests as held by it (T^s_p = o_p,
    so VoI 0), as it counts the cells it sent."""
    plan_band: int | None = None
    """Cells that cannot change the seeker's plan: only cells within plan_band x (n_h // 2)
    cells (Chebyshev; the unit is half the supporter's window, so the band scales with the
    map's n_h) of the seeker's reported path (position, way-points, goal) are informative
    (D^s); None = every explored cell, the paper's."""

    def with_profile(self, profile: str) -> "Params":
        """These parameters under a profile: ``paper`` as they are (the defaults are the paper's),
        ``beyond`` with every extension that measured better (PROFILES, docs/decisions.md)."""
        if profile not in PROFILES:
            raise ConfigError(f"profile: must be one of {', '.join(PROFILES)} (got {profile!r})")
        return replace(self, **PROFILES[profile]).validate()

    def validate(self) -> "Params":
        def bad(name: str, why: str) -> ConfigError:
            got = repr(getattr(self, name))
            return ConfigError(f"params.{name}: {why} (got {got if len(got) <= 60 else got[:57] + '...'})")

        for name in ("phi_min", "phi_max", "phi_obs", "phi_u", "m", "n_s", "n_h", "T", "ack_timeout",
                     "silence_steps", "request_max_age"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise bad(name, "must be an integer")
        for name in ("w1", "w2", "beta", "alpha", "lambda1", "sigma", "b_min_scale"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise bad(name, "must be a finite number")
        if not 0 <= self.phi_min <= 255:
            raise bad("phi_min", "must lie in [0, 255]")
        if not self.phi_min < self.phi_max <= 255:
            raise bad("phi_max", "need phi_min < phi_max <= 255")
        if not self.phi_min <= self.phi_obs <= self.phi_max:
            raise bad("phi_obs", "must lie in [phi_min, phi_max]")
        if not self.phi_min <= self.phi_u <= self.phi_obs:
            raise bad("phi_u", "must lie in [phi_min, phi_obs] (unknown cells are optimistic)")
        if self.m < 1:
            raise bad("m", "must be >= 1")
        for name in ("n_s", "n_h"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                raise bad(name, "must be a positive odd integer (a window centred on the agent)")
        if self.T < 1:
            raise bad("T", "must be >= 1 step")
        for name in ("ack_timeout", "silence_steps"):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1 step")
        if self.request_max_age < 0:
            raise bad("request_max_age", "must be >= 0 steps")
        for name in ("w1", "w2", "alpha", "b_min_scale"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        if self.beta <= 0:
            raise bad("beta", "must be > 0 (baseline interest)")
        if self.lambda1 <= 0:
            raise bad("lambda1", "must be > 0")
        if self.sigma <= 0:
            raise bad("sigma", "must be > 0")
        if self.roi_weight_order not in ROI_ORDERS:
            raise bad("roi_weight_order", f"must be one of {', '.join(ROI_ORDERS)}")
        if not isinstance(self.seeker_knowledge, bool):
            raise bad("seeker_knowledge", "must be true or false")
        if self.plan_band is not None and (not isinstance(self.plan_band, int) or isinstance(self.plan_band, bool)
                                           or self.plan_band < 0):
            raise bad("plan_band", "must be an integer >= 0 (half supporter windows) or omitted")
        if self.b0_bits is not None and (not isinstance(self.b0_bits, int) or self.b0_bits < 1):
            raise bad("b0_bits", "must be a positive integer or omitted")
        return self

    @classmethod
    def from_mapping(cls, data: dict[str, Any] | None, where: str = "params") -> "Params":
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: must be a mapping of parameter names to values (got {type(data).__name__})")
        data = dict(data)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        # YAML gives 7 and 7.0 alike; keep ints where the field is an int.
        for f in fields(cls):
            if f.name in data and f.type in ("int", "int | None") and isinstance(data[f.name], float):
                if data[f.name].is_integer():
                    data[f.name] = int(data[f.name])
        return replace(cls(), **data).validate()

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
