"""The supporter (UAV): its map, where it flies and what it sends (Sections III-C to III-E).

Where to fly: eqs. 7-11 (services.core.exploration); what to send: eqs.
12-14 (services.core.voi); how much: eq. 15 (services.core.allocation).

Pure state. Each step the caller feeds the supporter's own observation, then
calls :meth:`Supporter.step` with the seekers' path requests; it returns the
map-cell messages to send and the supporter then reports the next cell to fly.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from protocol.messages import Cell, CellValue, MapCells, PathRequest, SensorPatch
from services.core.allocation import allocate_bandwidth
from services.core.exploration import EXPLORATION_CASES, ExplorationState, select_waypoints, unexplored_waypoints
from services.core.params import Params
from services.core.voi import (explored_waypoints, informative_mask, region_of_interest, select_cells, transfer_map,
                               value_of_information)

EXPLORATIONS = ("default", "utility")
POLICIES = ("none", "fi", "milp")


@dataclass
class StepReport:
    """What the supporter decided in one step (for logs, tests and figures)."""

    step: int
    chi_star_seeker: int | None = None
    mode: str = "default"
    case: str | None = None
    """The case of the switch of eq. 11 taken this step (index 1 only): default, keep or new."""
    allocation: dict[int, int] = field(default_factory=dict)
    informative: dict[int, int] = field(default_factory=dict)


@dataclass
class Supporter:
    shape: tuple[int, int]  # (H, W)
    start: Cell
    params: Params
    seeker_ids: Sequence[int]
    exploration: str = "utility"  # "default" (index 0) or "utility" (index 1)
    policy: str = "milp"  # "none" (UI), "fi" or "milp"
    budget_cells: int | None = None
    b0: int = 17
    pos: Cell = field(init=False)
    known: np.ndarray = field(init=False, repr=False)
    occ: np.ndarray = field(init=False, repr=False)
    sent: dict[int, np.ndarray] = field(init=False, repr=False)
    trajectory: list[Cell] = field(init=False)
    cells_sent: int = field(init=False, default=0)
    cells_sent_to: dict[int, int] = field(init=False)
    last_observation: list[CellValue] = field(init=False, default_factory=list)
    nav: ExplorationState = field(init=False, repr=False)
    reliable: bool = False
    """MILP only: T^s records only what a seeker acknowledged; unacknowledged cells
    return to the candidates after ``params.ack_timeout`` steps. On a perfect link
    the ack of step t arrives before the decision of step t + 1, so this changes
    nothing against the paper."""
    cells_resent: int = field(init=False, default=0)
    _seq: dict[int, int] = field(init=False, repr=False)
    _last_request: dict[int, tuple[int, PathRequest]] = field(init=False, repr=False)
    _inflight: dict[int, dict[int, tuple[int, list[Cell]]]] = field(init=False, repr=False)
    _expired: dict[int, dict[int, list[Cell]]] = field(init=False, repr=False)
    _pending: dict[int, np.ndarray] = field(init=False, repr=False)
    _returned: dict[int, np.ndarray] = field(init=False, repr=False)
    _seeker_has: dict[int, np.ndarray] = field(init=False, repr=False)
    """Beyond the paper (params.seeker_knowledge): the cells each seeker has sensed itself, inferred
    from the positions in its path requests (the n_s x n_s window around every reported position)."""

    def __post_init__(self) -> None:
        if self.exploration not in EXPLORATIONS:
            raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {self.exploration!r}")
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.policy == "milp" and (self.budget_cells is None or self.budget_cells < 0):
            raise ValueError("the milp policy needs a budget_cells >= 0")
        h, w = self.shape
        self.pos = self.start
        self.known = np.zeros(self.shape, dtype=bool)
        self.occ = np.zeros(self.shape, dtype=np.int16)
        self.sent = {sid: np.zeros(self.shape, dtype=bool) for sid in self.seeker_ids}
        self.cells_sent_to = {sid: 0 for sid in self.seeker_ids}
        self._seq = {sid: 0 for sid in self.seeker_ids}
        self._last_request = {}
        self._inflight = {sid: {} for sid in self.seeker_ids}
        self._expired = {sid: {} for sid in self.seeker_ids}
        self._pending = {sid: np.zeros(self.shape, dtype=bool) for sid in self.seeker_ids}
        self._returned = {sid: np.zeros(self.shape, dtype=bool) for sid in self.seeker_ids}
        self._seeker_has = {sid: np.zeros(self.shape, dtype=bool) for sid in self.seeker_ids}
        self.trajectory = [self.start]
        self.nav = ExplorationState(w, h, self.params.n_h, self.params.lambda1)

    # -- sensing --------------------------------------------------------
    def observe_patch(self, patch: SensorPatch) -> None:
        """Merge an n_h x n_h sensor patch into M^h_e (the same as ``observe(patch.cells())``)."""
        ys = slice(patch.y0, patch.y0 + patch.height)
        xs = slice(patch.x0, patch.x0 + patch.width)
        self.known[ys, xs] = True
        self.occ[ys, xs] = np.asarray(patch.values, dtype=self.occ.dtype).reshape(patch.height, patch.width)
        # Only FI sends the observation as cells; the others need no list of it.
        self.last_observation = patch.cells() if self.policy == "fi" else []

    def observe(self, cells: Iterable[CellValue]) -> None:
        """Merge the supporter's n_h x n_h observation into M^h_e."""
        obs = []
        for o, x, y in cells:
            self.known[y, x] = True
            self.occ[y, x] = o
            obs.append((o, x, y))
        self.last_observation = obs

    # -- acknowledgments --------------------------------------------------
    def ack(self, sid: int, seq: int, bitmap: int) -> None:
        """A seeker's CellsAck: message ``seq`` and ``seq - 1 - i`` for each bit i arrived.

        Their cells enter X_T (so T^s, eq. 12) — late acks of messages already
        given up on too: T^s records exactly what the seeker has.
        """
        if sid not in self._inflight:
            return
        seqs = [seq] + [(seq - 1 - i) & 0xFFFF for i in range(32) if bitmap >> i & 1]
        for s in seqs:
            cells = self._inflight[sid].pop(s, (None, None))[1]
            if cells is None:
                cells = self._expired[sid].pop(s, None)
            for x, y in cells or ():
                self.sent[sid][y, x] = True
                self._pending[sid][y, x] = False
                self._returned[sid][y, x] = False

    def _expire(self, sid: int, step: int) -> None:
        """Messages unacknowledged for ack_timeout steps are taken for lost: their cells return."""
        for s, (sent_at, cells) in list(self._inflight[sid].items()):
            if step - sent_at >= self.params.ack_timeout:
                del self._inflight[sid][s]
                expired = self._expired[sid]
                expired[s] = cells
                while len(expired) > 64:  # an ack never reaches further back than 33 messages
                    expired.pop(next(iter(expired)))
                for x, y in cells:
                    if not self.sent[sid][y, x]:
                        self._pending[sid][y, x] = False
                        self._returned[sid][y, x] = True

    # -- one step -------------------------------------------------------
    def step(self, step: int, requests: Mapping[int, PathRequest], active: Sequence[int]) -> tuple[list[MapCells], StepReport]:
        """Decide where to fly next and what to send this step.

        ``requests`` holds this step's path request of each active seeker that
        sent one; ``active`` lists the seekers that have not reached their goal.
        """
        report = StepReport(step)
        # The newest request of each seeker (a radio may delay, reorder or lose
        # them), used for up to request_max_age steps after it arrived.
        for sid, req in requests.items():
            last = self._last_request.get(sid)
            if last is None or req.step >= last[1].step:
                self._last_request[sid] = (step, req)
            if self.params.seeker_knowledge and req.pos is not None and sid in self._seeker_has:
                mark_window(self._seeker_has[sid], req.pos, self.params.n_s)
        requests = {sid: r for sid, (got, r) in self._last_request.items()
                    if sid in active and step - got <= self.params.request_max_age}
        self._decide_motion(requests, active, report)
        out: list[MapCells] = []
        if self.policy == "fi":
            # FI is unbudgeted and informs "at every time step" (Section IV): the period T does not apply.
            out = self._send_fi(step, active)
        elif self.policy == "milp" and step % self.params.T == 0:
            out = self._send_milp(step, requests, active, report)
        if self.policy != "none":
            # Exactly one message per active seeker and step, possibly empty: a
            # seeker in lockstep knows the supporter is done with it this step.
            have = {m.seeker for m in out}
            out += [MapCells(sid, step, self.b0, (), self._seq[sid]) for sid in active if sid not in have]
            out.sort(key=lambda m: m.seeker)
        report.mode = self.nav.mode
        return out, report

    def _decide_motion(self, requests: Mapping[int, PathRequest], active: Sequence[int], report: StepReport) -> None:
        if self.exploration == "default":
            self.nav.follow_default(self.pos)
            return
        chis: dict[int, list[Cell]] = {}
        eps: dict[int, float] = {}
        for sid in active:
            req = requests.get(sid)
            if req is None:
                continue
            chis[sid] = unexplored_waypoints(req.waypoints, self.known)  # chi^s, eq. (7)
            eps[sid] = req.epsilon
        sid, chi_star = select_waypoints(chis, eps, self.pos, self.params.w1, self.params.w2)
        report.chi_star_seeker = sid
        report.case = self.nav.decide(chi_star, self.pos, sid)

    def _message(self, sid: int, step: int, cells: list[CellValue]) -> MapCells:
        seq = self._seq[sid]
        self._seq[sid] = (seq + 1) & 0xFFFF
        self.cells_sent += len(cells)
        self.cells_sent_to[sid] += len(cells)
        return MapCells(sid, step, self.b0, tuple(cells), seq)

    def _send_fi(self, step: int, active: Sequence[int]) -> list[MapCells]:
        """FI baseline: the whole current observation to every active seeker, unbudgeted."""
        if not self.last_observation:
            return []
        return [self._message(sid, step, list(self.last_observation)) for sid in active]

    def _send_milp(self, step: int, requests: Mapping[int, PathRequest], active: Sequence[int],
                   report: StepReport) -> list[MapCells]:
        """VoI (eqs. 12-14), the MILP allocation (eq. 15) and the cell selection."""
        p = self.params
        sids = [sid for sid in active if sid in requests]
        if not sids:
            return []
        vois = {}
        counts = []
        epsilons = []
        for sid in sids:
            req = requests[sid]
            if self.reliable:
                self._expire(sid, step)
            # Upsilon^s: the way-points the supporter has explored (footnote of eq. 13)
            upsilon = explored_waypoints(req.waypoints, self.known)
            roi = region_of_interest(self.shape, upsilon, p.alpha, p.beta, p.sigma, p.roi_weight_order)
            holds = self.sent[sid]
            if p.seeker_knowledge:
                # what it sensed itself counts as held: T^s_p = o_p there, so VoI 0 (beyond the paper)
                holds = holds | self._seeker_has[sid]
            t_prev = transfer_map(holds, self.occ, p.phi_u)
            voi = value_of_information(roi, t_prev, self.occ, self.known)
            if p.plan_band is not None:
                # cells far from everything the seeker reported cannot change its plan (beyond the paper)
                voi[~plan_band_mask(self.shape, req, p.plan_band * (p.n_h // 2))] = 0.0
            if self.reliable:
                voi[self._pending[sid]] = 0.0  # in flight: neither informative nor a candidate
            vois[sid] = voi
            counts.append(int(np.count_nonzero(informative_mask(voi))))
            epsilons.append(float(req.epsilon))
        budget = int(self.budget_cells or 0)
        n_total = max(len(self.seeker_ids), 1)
        min_cells = [p.b_min_scale * e * budget / n_total for e in epsilons]
        alloc = allocate_bandwidth(epsilons, counts, budget, min_cells)
        out = []
        for sid, b, d in zip(sids, alloc, counts):
            report.allocation[sid] = int(b)
            report.informative[sid] = d
            if b <= 0:
                continue
            chosen = select_cells(vois[sid], int(b))
            cells = [(int(self.occ[y, x]), x, y) for (x, y) in chosen]
            msg = self._message(sid, step, cells)
            if self.reliable:
                returned = self._returned[sid]
                for x, y in chosen:
                    self._pending[sid][y, x] = True
                    if returned[y, x]:
                        self.cells_resent += 1
                        returned[y, x] = False
                self._inflight[sid][msg.seq] = (step, list(chosen))
            else:
                for x, y in chosen:
                    self.sent[sid][y, x] = True  # X_T(t) = X_T(t-1) U X(t)
            out.append(msg)
        return out

    # -- motion ---------------------------------------------------------
    def next_cell(self) -> Cell:
        return self.nav.next_cell(self.pos)

    def moved(self, pos: Cell) -> None:
        self.pos = pos
        self.trajectory.append(pos)


def mark_window(mask: np.ndarray, pos: Cell, n: int) -> None:
    """Set the n x n window centred on ``pos`` (clipped to the map) in ``mask``."""
    r = n // 2
    x, y = pos
    mask[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = True


def plan_band_mask(shape: tuple[int, int], req: PathRequest, band: int) -> np.ndarray:
    """The cells within Chebyshev distance ``band`` of the seeker's reported path (beyond the paper).

    The reported path is its position (when the request carries it), its way-points
    rho (eq. 5, every m-th unknown cell of pi_hat) and its goal. A costlier-than-assumed
    cell off the seeker's path cannot change its optimal plan; a cheaper one far from
    it could only through a long detour. With band >= m - 1 every unknown cell of
    pi_hat near a way-point lies inside.
    """
    mask = np.zeros(shape, dtype=bool)
    pts = list(req.waypoints) + [req.goal] + ([req.pos] if req.pos is not None else [])
    for q in pts:
        mark_window(mask, q, 2 * band + 1)
    return mask


def paper_cells(policy: str, n_h: int, n_seekers: int, steps: int, cells_sent: int) -> int:
    """The paper's count of the supporter's data (its Tables 1-2), in cells.

    FI: a full n_h x n_h window to every seeker of R, arrived ones included,
    at every step 0..steps: n_h² · |R| · (steps + 1) (9996 = 49·3·68 and
    9114 = 49·3·62 in Tables 1-2). MILP sends each cell once and the paper
    counts what it sent, so there (and for UI) it is ``cells_sent``.
    ``cells_sent`` stays what really went on the wire (windows clipped at the
    map's edge, nothing to arrived seekers).
    """
    if policy == "fi":
        return n_h * n_h * n_seekers * (steps + 1)
    return cells_sent


def run_accounting(policy: str, exploration: str, n_h: int, n_seekers: int, steps: int, cells_sent: int,
                   b0: int, cases: dict[str, int] | None) -> dict:
    """result.json's extra fields: the paper's data count beside ours, and the eq. 11 case counts (index 1)."""
    cells = paper_cells(policy, n_h, n_seekers, steps, cells_sent)
    out: dict = {"cells_sent_paper": cells, "bits_sent_paper": cells * b0}
    if exploration == "utility" and policy != "none" and cases is not None:
        out["exploration"] = {k: int(cases.get(k, 0)) for k in EXPLORATION_CASES}
    return out
