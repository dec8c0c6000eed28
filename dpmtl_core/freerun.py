"""The free-running agent: a sans-IO core that ticks on its own clock and never waits (README: "Free-running agents").

The lock-step core (:mod:`dpmtl_core.agent_core`) starts step t + 1 only when every neighbour's
output of step t is in, and every agent derives one gossip schedule from the seed. Here each
agent steps on its own clock with period T (``[run] period_s``) and uses what it holds:

* **Ticks.** Step k is due at ``start + k·T`` on the agent's clock. At a tick the agent draws its
  noise and publishes ỹ_i[k] at once (:meth:`FreeCore.on_deadline`), then estimates and solves
  (:meth:`FreeCore.solve`) and applies (:meth:`FreeCore.finish_tick`). The MILP's deadline is
  ``deadline·T`` after the tick was due: a plan that is later is discarded and the previous plan
  shifted by one step is applied (``milp_status = "missed"``). HiGHS keeps the scenario's
  ``controller.time_limit_s``: cutting it to the deadline made the solves slower, not faster
  (README, "Free-running agents"). Steps the agent did not run at all
  (it was frozen, or its process was dead) are caught up at the next tick with the shifted plan
  too; each such step is a deadline miss.
* **Outputs with their step stamps.** ỹ_j[k] heard from a neighbour is kept by (k, j) and used in
  the Kalman filter at step k, however late it came, as long as k is within ``max_age`` periods
  of the current step (a fixed-lag filter, :class:`FreeEstimator`); older ones are discarded and
  counted (``stale``). A row not heard at a step is predicted.
* **Poisson gossip.** The agent wakes at the events of its own Poisson clock of rate
  R/(n·T), R = ``graph.rounds``: over the network R wakes per period, as the lock-step schedule
  has R rounds per step (``graph.exchange`` is lock-step only: wakes are always pairwise, with
  the pairwise design P). A wake picks a partner by the agent's row of P over its live neighbours and sends a
  :class:`~dpmtl_core.messages.FreeRequest` with its ζ_i (a snapshot) and an exchange id
  ``xid`` (``step·XID_PER_STEP + count``: increasing, also across a rejoin). An agent in an exchange (asking,
  or answering and not yet told the outcome) declines (:attr:`Received.declined`); a wake while
  in an exchange is skipped.
* **Atomic exchanges.** The partner answers with its own ζ snapshot and waits. The asking agent
  commits when the reply arrives within ``exchange_timeout``, and aborts otherwise. Its decision
  goes out at once, in a repeat of its current output (the same ỹ), and in every later output:
  ``exchanges`` lists, per neighbour, the id of the last exchange decided and of the last
  committed, so the partner learns it from any output that arrives, and applies iff the
  committed id is its own (a later one cannot have been committed while it waited). Both then
  apply the same pairwise W of the snapshots in delta form,
  ζ ← ζ + (ζ_other − ζ_own)/2, so Σ ζ is preserved whatever happened to ζ in between. A
  partner whose asker is lost stops waiting but keeps the snapshots: if the asker comes back
  and says it committed, the exchange is applied late; so both apply it or neither.
* **Certificate.** The controller's confidence offsets come from ρ_free
  (:mod:`dpmtl_core.free_bound`, docs/theory.md §13), not from the lock-step ρ, which assumes
  one exchange per round and every output of the step. A tick is certified only when the plan
  met the offsets and the bound's local conditions hold at that tick: no exchange of the agent
  open or undecided, no missed deadline, and none of the lasting reasons (the agent rejoined or
  exchanged with a rejoined agent, a neighbour was lost, steps were not run, a neighbour's clock
  or a reply's round trip went beyond what the scenario declares, a declared fault). Every other
  tick is recorded uncertified (confidence 0), its reason counted in :meth:`FreeCore.stats`
  (``uncertified``; :data:`UNCERTIFIED_REASONS`). The bound is proven under the declared
  network and clocks (docs/theory.md §13); on a lossy network the asker sends each decision in
  :attr:`FreeCore.copies` copies, and the small chance that all are lost is added to γ_min.
* **Update order.** ``estimator.order`` changes nothing here: increments enter at the ticks and
  exchanges happen in between under either order, and the bound is the one for that sequence.
* **Nothing to plan.** An agent whose own and system formulas are both "true" applies u = 0
  (optimal: the cost is Σ‖u‖²) without a controller or a Kalman filter.
* **Rejoin.** A core built with ``rejoin`` (the plant's state when the process died) starts a
  fresh filter from the public prior and its own measurement, catches up the missed steps with
  the shifted plan, and is ``fresh``: at its first exchange it takes the partner's ζ (the partner
  keeps its own) instead of averaging.

Times are on the transport's clock for this agent (a virtual clock with drift in the simulator,
the host's wall clock, ``time.time()``, in the Zenoh runtime); the core never reads one.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from dpmtl_core import feasibility, gossip, mtl, seeding
from dpmtl_core.agent_base import AgentBase, Received, _tup
from dpmtl_core.controller import Plan, make_controller
from dpmtl_core.estimation import ConsensusCopy, KalmanFilter, own_filters
from dpmtl_core.free_bound import DECLARED_FAULT, FreeBound, free_rho, latest_step, round_trip
from dpmtl_core.messages import (DEADLINE, NOT_RUN, Event, FreeMessage, FreeOutput, FreeReply, FreeRequest,
                                 StepRecord)
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup

#: Exchange ids per step: ``xid = step · XID_PER_STEP + count``; a step's further wakes are skipped.
XID_PER_STEP = 4096
#: The counts a free-running agent keeps (its ``end`` event's detail, and ``summary["async"]``).
FREE_COUNTS = ("published", "repeated", "gossip", "exchanges", "declined", "aborted", "skipped_wakes", "stale",
               "rejected", "deadline_misses", "certified")

#: Why a free-running tick is not certified (``stats()["uncertified"]``, ``summary["async"]["uncertified"]``),
#: besides :data:`dpmtl_core.free_bound.DECLARED_FAULT`. ``REJOINED`` … ``SLOW_EXCHANGE`` last for the rest
#: of the process (:attr:`FreeCore.voided`): the bound's premises no longer hold (docs/theory.md §13, step 7).
REJOINED = "rejoined"
FRESH_PARTNER = "exchanged with a rejoined agent"
NEIGHBOUR_LOST = "neighbour lost"
STEPS_NOT_RUN = "steps not run"
CLOCK_SKEW = "clock beyond the declared offset and drift"
SLOW_EXCHANGE = "round trip beyond the declared delay"
UNDECIDED = "exchange open or undecided"
DEADLINE_MISSED = "deadline missed"
NOT_REACHED = "certificate not reached"
UNCERTIFIED_REASONS = (DECLARED_FAULT, REJOINED, FRESH_PARTNER, NEIGHBOUR_LOST, STEPS_NOT_RUN, CLOCK_SKEW,
                       SLOW_EXCHANGE, UNDECIDED, DEADLINE_MISSED, NOT_REACHED)
#: Slack for comparing times on one clock (rounding of the clock conversions).
_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Plant:
    """The robot, which outlives its controller process: at step ``t`` (the first step without a
    record) it is at ``s``; ``previous`` is the last plan's own inputs (2H × d), which it keeps
    executing shifted (:meth:`Controller.missed`) until a controller is back."""

    t: int
    s: tuple[float, ...]
    previous: tuple[tuple[float, ...], ...] | None

    def to_wire(self) -> dict[str, Any]:
        return {"t": self.t, "s": list(self.s), "previous": None if self.previous is None else
                [list(r) for r in self.previous]}

    @classmethod
    def from_wire(cls, d: object, scenario: Scenario) -> "Plant":
        """The plant :meth:`to_wire` wrote for ``scenario``; ValueError naming the field otherwise."""
        def numbers(field: str, v: object, n: int) -> tuple[float, ...]:
            if type(v) is not list or len(v) != n or not all(type(x) in (int, float) and math.isfinite(x) for x in v):
                raise ValueError(f"{field}: expected {n} finite numbers, got {v!r}")
            return tuple(float(x) for x in v)

        if type(d) is not dict or set(d) != {"t", "s", "previous"}:
            raise ValueError(f"expected a map with exactly t, s and previous, got {d!r:.80}")
        t = d["t"]
        if type(t) is not int or not 0 <= t <= scenario.steps:
            raise ValueError(f"t: expected a step in 0..{scenario.steps}, got {t!r}")
        prev = d["previous"]
        if prev is not None and (type(prev) is not list or len(prev) != 2 * scenario.horizon):
            raise ValueError(f"previous: expected {2 * scenario.horizon} planned inputs or null")
        return cls(t, numbers("s", d["s"], scenario.dim), None if prev is None else tuple(
            numbers(f"previous[{k}]", r, scenario.dim) for k, r in enumerate(prev)))


class FreeEstimator:
    """Agent i's Kalman filter, consensus input, ζ_i and copy ζ̂^i for free-running steps.

    As :class:`~dpmtl_core.estimation.AgentEstimator` (docs/theory.md §3, §6), except: outputs come with
    their step stamps and may arrive late or out of order, so the filter is *fixed-lag*: the
    filter of step ``t − max_age`` is kept, and every step re-runs the steps after it with the
    outputs held for each (tiny: n rows, d coordinates). ζ_i moves by its own increments at each
    step, ζ_i[t] = ζ_i[t−1] + z_i[t] − z_i[t−1], and by exchanges whenever they are decided
    (:meth:`exchange`). ``first``: the first step (0, or the step a rejoined agent starts at).
    """

    #: Keep the window's filters between steps (False: re-run the whole window every step, the
    #: path before, which gives the same numbers; the bench's side-by-side figures).
    reuse_filters = True

    def __init__(self, scenario: Scenario, agent: int, V: np.ndarray, max_age: int, first: int = 0,
                 planning: bool = True) -> None:
        n, d = scenario.n, scenario.dim
        self.planning = planning                    # False: no Kalman filter and no copy (nothing to plan)
        self._row, self._n, self._d, self.max_age, self._first = agent - 1, n, d, max_age, first
        # without planning, the true state needs no filter at all (z_i = s_i)
        self._bare = not planning and scenario.consensus_input == "true-state"
        self._base_filter, self._input = (None, None) if self._bare else own_filters(scenario, agent)
        self._base = first - 1                      # the step _base_filter is at
        self._ys: dict[int, dict[int, np.ndarray]] = {}     # step -> row -> ỹ of that step
        self._own: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # step -> (s_i, u_i)
        # The filters of steps _base + 1 .. t as the last make_step left them, and the first step
        # whose outputs changed since: a step re-runs only from there (the rest would come out
        # the same, bit for bit), O(1) steps of the n-row filter instead of max_age.
        self._chain: dict[int, KalmanFilter] = {}
        self._dirty = first
        self._V = np.asarray(V, dtype=float)
        self.t = first - 1
        self.z = np.zeros(d)                        # z_i of the last step estimated
        self.zeta: np.ndarray | None = None         # ζ_i now
        self._copy: ConsensusCopy | None = None
        self.newest: dict[int, int] = {}            # neighbour id -> newest step heard from it

    def hear(self, j: int, k: int, y: np.ndarray) -> bool:
        """ỹ_j[k] arrived; False when it is too old to be used (its step's filter is fixed)."""
        if k <= self._base:
            return False
        if self.planning:
            rows = self._ys.setdefault(k, {})
            if j - 1 not in rows:
                rows[j - 1] = np.asarray(y, dtype=float)
                self._dirty = min(self._dirty, k)
        self.newest[j] = max(k, self.newest.get(j, k))
        return True

    def _advance(self, f: KalmanFilter, k: int) -> None:
        """Step ``k`` of the filter ``f`` in place. The own input does not enter: the own row's
        prediction is overwritten by the exact own state (:meth:`KalmanFilter.set_exact`), which
        is why a step's filter depends only on its outputs and the own states."""
        if k > self._first:
            f.predict()
        rows = self._ys.get(k, {})
        y = np.zeros((self._n, self._d))
        mask = np.zeros(self._n, dtype=bool)
        for r, v in rows.items():
            y[r], mask[r] = v, True
        f.update(y, mask)
        f.set_exact(self._row, self._own[k][0])

    def make_step(self, t: int, s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                       np.ndarray]:
        """Estimate step t (in order): (z_i[t], ζ_i[t], ŝ^i[t], ζ̂^i[t]); then :meth:`applied`.
        Without ``planning``, ŝ^i and ζ̂^i are None (the filter is not run)."""
        if t != self.t + 1:
            raise ValueError(f"t must be {self.t + 1}, got {t}")
        if not self.planning:   # the true state needs no filter (the same z as ConsensusInput.step gives)
            z = np.array(s, dtype=float) if self._bare else self._input.step(y, true_state=s)
            self.zeta = z.copy() if self.zeta is None else self.zeta + z - self.z
            self.t, self.z = t, z
            return z, self.zeta.copy(), None, None
        self._own[t] = (np.asarray(s, dtype=float), np.zeros(self._d))
        if not self.reuse_filters:
            self._dirty = self._base + 1
        while self._base < t - self.max_age:
            self._base += 1
            kept = self._chain.pop(self._base, None)
            if kept is not None and self._base < self._dirty:
                self._base_filter = kept
            else:
                self._advance(self._base_filter, self._base)
            self._ys.pop(self._base, None)
            self._own.pop(self._base - 1, None)
        f = self._base_filter
        for k in range(self._base + 1, t + 1):
            kept = self._chain.get(k)
            if kept is not None and k < self._dirty:
                f = kept
                continue
            f = f.copy()
            self._advance(f, k)
            self._chain[k] = f
        self._dirty = t + 1
        s_hat = f.mean
        z = self._input.step(y, true_state=s)
        if self._copy is None:
            self.zeta = z.copy()
            self._copy = ConsensusCopy(self._row, self._V, z, s_hat)
        else:
            self.zeta = self.zeta + z - self.z
            self._copy.advance(self.zeta, s_hat)
        self.t, self.z = t, z
        return z, self.zeta.copy(), s_hat, self._copy.zeta

    def applied(self, u: np.ndarray) -> None:
        """The input u_i applied at the step just estimated."""
        if not self.planning:
            return
        s, _ = self._own[self.t]
        self._own[self.t] = (s, np.asarray(u, dtype=float))

    def exchange(self, partner: int, own: np.ndarray, theirs: np.ndarray, weight: float) -> None:
        """Apply a decided exchange with ``partner`` of the snapshots ``own`` and ``theirs``:
        ζ_i += weight·(theirs − own) (weight ½: the pairwise average; 1: a fresh agent takes the
        partner's ζ; 0: its partner is fresh and takes this one's). The partner moves by
        1 − weight towards ``own``; the copy's partner row becomes that post-exchange value."""
        own, theirs = np.asarray(own, dtype=float), np.asarray(theirs, dtype=float)
        self.zeta = self.zeta + weight * (theirs - own)
        if self._copy is None:
            return
        self._copy.set_row(self._row, self.zeta)
        self._copy.set_row(partner - 1, theirs + (1.0 - weight) * (own - theirs))


@dataclass
class _Open:
    """The exchange this agent asked for and has not decided."""

    xid: int
    partner: int
    zeta: np.ndarray
    at: float


@dataclass
class _Waiting:
    """An exchange this agent answered: the asker's decision is awaited (or, once the asker is
    lost, only remembered, in case it comes back and says it committed)."""

    xid: int
    asker: int
    own: np.ndarray
    theirs: np.ndarray
    weight: float
    blocking: bool = True


class FreeCore(AgentBase):
    """Free-running agent ``agent`` of ``scenario`` (see the module docstring for the protocol).

    The transport's loop: wait until :meth:`next_deadline` or a message; give messages to
    :meth:`receive` and deadlines to :meth:`on_deadline`, sending what they return; when
    :attr:`solving` is set, call :meth:`solve`, then :meth:`finish_tick` with the time it finished,
    and record the step records it returns. ``start``: when step 0 is due on this agent's clock;
    ``rejoin``: the plant of a restarted agent (its first step is ``rejoin.t`` or later).
    """

    def __init__(self, scenario: Scenario, agent: int, setup: Setup | None = None, *, start: float = 0.0,
                 noise_rng: np.random.Generator | None = None, strategy: str = "lp-first",
                 rejoin: Plant | None = None, bound: FreeBound | None = None) -> None:
        first = 0 if rejoin is None else rejoin.t
        index = None if rejoin is None else first    # a rejoined agent draws from streams of its own
        self._init_agent(scenario, agent, noise_rng, FREE_COUNTS, index)
        spec = self.spec
        setup = setup or Setup.of(scenario)
        self.design = setup.design
        self.bound = bound if bound is not None else free_rho(scenario, setup.design.P, setup.design.lambda2)
        self.rho = self.bound.for_agent(agent)
        self._clock_rng = seeding.generator(scenario.seed, "gossip_clock", agent, index)
        self.period, self.start = float(scenario.period_s), float(start)
        self.rate = scenario.rounds / (scenario.n * self.period)     # Poisson wakes per second: R per period
        # nothing to plan (both formulas "true"): u = 0 is optimal, so no MILP and no filter
        self.trivial = isinstance(spec.formula, mtl.TrueF) and isinstance(scenario.system, mtl.TrueF)
        # the chance that a whole decision is lost is charged to 1 − γ_min (docs/theory.md §13)
        self.copies, self.budget = self.bound.block.copies, self.bound.block.budget
        planned = scenario if self.budget == 0.0 else scenario.with_values(
            {"system.gamma_min": min(float(scenario.gamma_min) + self.budget, 1.0 - 1e-12)})
        self.controller = None if self.trivial else make_controller(planned, agent, self.design.V, self.rho, strategy)
        self.estimator = FreeEstimator(scenario, agent, self.design.V, scenario.max_age, first, planning=not self.trivial)
        self.t = first - 1                                 # the last step begun
        self.s = np.array(spec.initial if rejoin is None else rejoin.s, dtype=float)
        if rejoin is not None and rejoin.previous is not None and self.controller is not None:
            self.controller.previous = np.array(rejoin.previous, dtype=float)
        self.rejoined = rejoin is not None
        self.fresh = rejoin is not None                    # takes ζ from its next exchange
        self.done = first >= scenario.steps
        self.solving = False
        self.y: np.ndarray | None = None
        self._next_wake = self.due(first) + self._clock_rng.exponential(1.0 / self.rate)
        self._open: _Open | None = None
        self._waiting: dict[int, _Waiting] = {}            # asker -> its undecided exchange
        self._decided: dict[int, list[int]] = {}           # neighbour -> [decided xid, committed xid]
        if rejoin is not None:   # everything asked before the crash counts as decided, none committed
            self._decided = {j: [first * XID_PER_STEP - 1, -1] for j in self.neighbours}
        self._xid_count = 0
        self._partner_since_tick: int | None = None
        self._records: list[StepRecord] = []
        self._work: tuple | None = None
        self.ages: Counter[int] = Counter()                # data age (periods) -> ticks x neighbours
        self.uncertified: Counter[str] = Counter()         # reason -> ticks not certified for it
        self.voided: str | None = REJOINED if rejoin is not None else None   # a lasting reason
        self._trivial_cache: tuple | None = None

    # -- time -------------------------------------------------------------------------------

    def due(self, k: int) -> float:
        """When step ``k`` is due on this agent's clock."""
        return self.start + k * self.period

    def next_deadline(self) -> float | None:
        """The earliest time :meth:`on_deadline` has something to do (None: the run is over)."""
        if self.done:
            return None
        due = [self.due(self.t + 1), self._next_wake]
        if self._open is not None:
            due.append(self._open.at + self.sc.exchange_timeout)
        return min(due)

    def on_deadline(self, now: float) -> list[FreeMessage]:
        """Act, in time order, on what is due at ``now``: a reply that timed out, gossip wakes,
        the tick (after which :attr:`solving` is set and the rest waits for :meth:`finish_tick`)."""
        out: list[FreeMessage] = []
        while not self.done and not self.solving:
            due = [(self._next_wake, 1), (self.due(self.t + 1), 2)]
            if self._open is not None:
                due.append((self._open.at + self.sc.exchange_timeout, 0))
            when, what = min(due)
            if when > now:
                break
            if what == 0:
                out += self._abort(now, "no reply")
            elif what == 1:
                self._next_wake += self._clock_rng.exponential(1.0 / self.rate)
                out += self._wake(now, float(self._clock_rng.random()))
            else:
                out += self._tick(now)
        return out

    def _wake(self, now: float, draw: float) -> list[FreeMessage]:
        if (self.estimator.zeta is None or self._open is not None or self._blocked or not self.live
                or self._xid_count >= XID_PER_STEP):
            self._counts["skipped_wakes"] += 1
            return []
        row = self.design.P[self.id - 1]
        live = [j for j in self.neighbours if j in self.live and row[j - 1] > 0]
        if not live:
            return []
        weights = np.array([row[j - 1] for j in live])
        cdf = np.cumsum(weights / weights.sum())
        partner = live[min(int(np.searchsorted(cdf, draw, side="right")), len(live) - 1)]
        xid = self.t * XID_PER_STEP + self._xid_count
        self._xid_count += 1
        self._open = _Open(xid, partner, self.estimator.zeta.copy(), now)
        self._counts["gossip"] += 1
        return [FreeRequest(self.id, partner, self.t, _tup(self.estimator.zeta), xid, self.fresh)]

    @property
    def _blocked(self) -> bool:
        return any(w.blocking for w in self._waiting.values())

    @property
    def busy(self) -> bool:
        """True while in an exchange (asking, or answering and not yet told): requests are declined."""
        return self._open is not None or self._blocked

    # -- the step ---------------------------------------------------------------------------

    def _tick(self, now: float) -> list[FreeMessage]:
        k = self.t + 1
        while self.due(k + 1) <= now and k + 1 < self.sc.steps:
            k += 1
        if self.rejoined and self._counts["published"] == 0:
            self._events.append(Event("rejoin", self.id, k, {"missed": [self.t + 1, k - 1] if k > self.t + 1 else []}))
        if k > self.t + 1:    # frozen, dead or late: its exchanges failed meanwhile
            self.voided = self.voided or STEPS_NOT_RUN
        for m in range(self.t + 1, k):        # steps this agent did not run
            self._begin(m)
            z, zeta, _, _ = self._estimate()
            self._record(self._missed(m, zeta, NOT_RUN), True, z, zeta, STEPS_NOT_RUN)
        self._begin(k)
        self.solving = True
        self._counts["published"] += 1
        return [FreeOutput(self.id, k, _tup(self.y), self._decisions())]

    def _begin(self, k: int) -> None:
        self.t, self._xid_count = k, 0
        self.y = self.spec.c * self.s + self.noise.draw()

    def _estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.estimator.make_step(self.t, self.s, self.y)

    def solve(self) -> None:
        """Estimate and solve the step begun at the last tick (the transport times this)."""
        if not self.solving:
            raise RuntimeError(f"agent {self.id}: no tick to solve")
        z, zeta, s_hat, zeta_hat = self._estimate()
        for j in self.neighbours:
            if j in self.estimator.newest:
                self.ages[max(0, self.t - self.estimator.newest[j])] += 1
        reason = self.voided or (UNDECIDED if self._open is not None or self._waiting else None)
        if self.controller is None:
            state, plan = None, self._trivial_plan()
        else:
            state = self.controller.checkpoint()
            plan = self.controller.make_step(self.t, self.s, s_hat, zeta_hat)
        self._work = (z, zeta, state, plan, reason)

    def finish_tick(self, now: float) -> list[StepRecord]:
        """The step's solve finished at ``now``: apply its plan, or, past the deadline, the
        shifted previous plan. Returns the records of the steps begun at the last tick."""
        z, zeta, state, plan, reason = self._work
        self._work = None
        self.solving = False
        late = now > self.due(self.t) + self.sc.deadline * self.period
        if late:   # thrown away; the record keeps how long the solve took
            if self.controller is not None:
                self.controller.restore(state)
            plan = replace(self._missed(self.t, zeta, DEADLINE), solve_ms=plan.solve_ms)
            reason = reason or DEADLINE_MISSED
        self._record(plan, late, z, zeta, reason)
        records, self._records = self._records, []
        return records

    def _missed(self, t: int, zeta: np.ndarray, why: str) -> Plan:
        """The plan of a step whose solve was not applied (:meth:`Controller.missed`)."""
        if self.controller is None:
            return replace(self._trivial_plan(), status="missed", fallback=why, certified=False, confidence=0.0)
        return self.controller.missed(t, self.s, zeta, why)

    def _trivial_plan(self) -> Plan:
        """Nothing to plan (both formulas "true"): u = 0, which is optimal (the cost is Σ‖u‖²),
        and η ⊨ true is certain."""
        key = _tup(self.s)
        if self._trivial_cache is not None and self._trivial_cache[0] == key:
            return self._trivial_cache[1]
        d, K = self.sc.dim, 2 * self.sc.horizon
        inputs = np.zeros((K, d))
        states = self.spec.a ** np.arange(K + 1.0)[:, None] * self.s[None, :]
        plan = Plan(u=np.zeros(d), inputs=inputs, states=states, centroid=np.full((K + 1, d), np.nan),
                    status="trivial", fallback=None, certified=True, confidence=1.0, robustness=math.inf,
                    objective=0.0, solve_ms=0.0, planned=np.zeros(self.sc.n, bool),
                    planned_inputs=np.zeros((0, K, d)), milp_solves=0,
                    problem=None, attempt=-1)
        self._trivial_cache = (key, plan)
        return plan

    def _record(self, plan: Plan, missed: bool, z: np.ndarray, zeta: np.ndarray, reason: str | None) -> None:
        t = self.t
        reason = self.bound.reason(t) or reason or (None if plan.certified else NOT_REACHED)
        certified = reason is None
        if certified:
            self._counts["certified"] += 1
        else:
            self.uncertified[reason] += 1
        explained = feasibility.event(plan, self.id, t)
        if explained is not None:
            self._events.append(explained)
        self._records.append(self._apply_step(
            plan, zeta=zeta, estimate=z, active=gossip.NO_AGENT, partner=self._partner_since_tick, rho=self.rho[t],
            certified=certified, confidence=max(0.0, plan.confidence - self.budget) if certified else 0.0))
        if missed:
            self._counts["deadline_misses"] += 1
        self._partner_since_tick = None

    def plant(self) -> Plant:
        """The robot after the last finished step (what a restarted process rejoins with)."""
        prev = None if self.controller is None else self.controller.previous
        return Plant(self.t + 1, _tup(self.s), None if prev is None else tuple(map(_tup, prev)))

    # -- messages ---------------------------------------------------------------------------

    def receive(self, msg: FreeMessage, now: float) -> Received:
        """Take a message from a neighbour at ``now``: what to send, why it was refused, and
        whether a gossip request was declined (the transport tells the asker, as it can)."""
        if msg.sender not in self.neighbours:
            return self._refuse(msg, "message from an agent that is not a neighbour")
        if isinstance(msg, FreeOutput):
            if msg.t >= self.sc.steps:
                return self._refuse(msg, f"output of step {msg.t} beyond the run")
            if not self.estimator.hear(msg.sender, msg.t, np.array(msg.y)) and self.estimator.t >= 0:
                self._counts["stale"] += 1
            if msg.t > latest_step(self.sc, now - self.start) + _TOLERANCE:   # its clock is beyond the declared
                self.voided = self.voided or CLOCK_SKEW
            for j, decided, committed in msg.exchanges:
                if j == self.id:
                    self._told(msg.sender, decided, committed)
            return Received([])
        if isinstance(msg, FreeRequest):
            if msg.target != self.id:
                return self._refuse(msg, "gossip request not for this agent")
            # busy, or still holding an undecided exchange of this asker (it was lost and is back)
            if self.done or self.estimator.zeta is None or self.solving or self.busy or msg.sender in self._waiting:
                self._counts["declined"] += 1
                return Received([], declined=True)
            own = self.estimator.zeta.copy()
            weight = self._weight(msg.fresh)
            self._waiting[msg.sender] = _Waiting(msg.xid, msg.sender, own, np.array(msg.zeta), weight)
            return Received([FreeReply(self.id, msg.sender, msg.t, _tup(own), _tup(self.y), msg.xid, self.fresh)])
        if isinstance(msg, FreeReply):
            o = self._open
            if o is None or msg.sender != o.partner or msg.xid != o.xid:
                return Received([])     # a reply after its time-out: the exchange is already aborted
            if now - o.at > round_trip(self.sc) + _TOLERANCE * max(1.0, self.period):
                self.voided = self.voided or SLOW_EXCHANGE     # the declared delay bound was broken
            self._apply(o.partner, o.zeta, np.array(msg.zeta), self._weight(msg.fresh))
            self._decided[o.partner] = [o.xid, o.xid]
            self._open = None
            return Received(self._repeat())
        raise TypeError(f"not a message: {msg!r}")

    def exchange_failed(self, partner: int, xid: int, now: float, reason: str) -> list[FreeMessage]:
        """The transport knows the reply to exchange ``xid`` will not come (declined, no
        queryable, an error reply): abort it now rather than at its time-out; what to send."""
        if self._open is not None and self._open.xid == xid and self._open.partner == partner:
            return self._abort(now, reason)
        return []

    def neighbour_lost(self, j: int, now: float) -> list[FreeMessage]:
        """Neighbour ``j`` is gone (its token, or silence for the lease): not asked any more;
        an exchange open with it is aborted (its decision goes out in a repeat of the current
        output, returned to be sent), one it asked for is no longer waited for."""
        if j not in self.live:
            return []
        self.live.discard(j)
        self.voided = self.voided or NEIGHBOUR_LOST
        self._events.append(Event("neighbour_lost", self.id, max(self.t, 0), {"neighbour": j}))
        out = self._abort(now, "partner lost") if self._open is not None and self._open.partner == j else []
        if j in self._waiting:
            self._waiting[j].blocking = False
        return out

    def neighbour_back(self, j: int, now: float) -> list[FreeMessage]:
        """Neighbour ``j`` is back (its token, or its outputs after a silence). It causes no
        message (an empty list): ``j`` is asked again from the next wake on."""
        if j in self.neighbours and j not in self.live:
            self.live.add(j)
            self._events.append(Event("neighbour_back", self.id, max(self.t, 0), {"neighbour": j}))
        return []

    @property
    def _event_t(self) -> int:
        return max(self.t, 0)

    def stats(self) -> dict[str, Any]:
        """The counts and the data-age histogram, for the agent's ``end`` event."""
        return {**{k: int(v) for k, v in sorted(self._counts.items())},
                "ages": {str(a): int(c) for a, c in sorted(self.ages.items())},
                "uncertified": {r: int(c) for r, c in sorted(self.uncertified.items())}}

    # -- helpers ----------------------------------------------------------------------------

    def _weight(self, other_fresh: bool) -> float:
        """How far this agent moves to the other's ζ: ½ (the pairwise average), or 1 / 0 when only
        this one / only the other has rejoined and not yet exchanged (it takes the other's ζ)."""
        return 0.5 if self.fresh == other_fresh else 1.0 if self.fresh else 0.0

    def _told(self, asker: int, decided: int, committed: int) -> None:
        w = self._waiting.get(asker)
        if w is None or decided < w.xid:
            return
        del self._waiting[asker]
        if committed == w.xid:
            self._apply(asker, w.own, w.theirs, w.weight)
        else:
            self._counts["aborted"] += 1

    def _apply(self, partner: int, own: np.ndarray, theirs: np.ndarray, weight: float) -> None:
        if weight != 0.5:     # one side takes the other's ζ: Σ ζ = Σ z no longer holds
            self.voided = self.voided or FRESH_PARTNER
        self.estimator.exchange(partner, own, theirs, weight)
        self._counts["exchanges"] += 1
        self._partner_since_tick = partner
        self.fresh = False

    def _abort(self, now: float, reason: str) -> list[FreeMessage]:
        o = self._open
        self._open = None
        prev = self._decided.get(o.partner, [-1, -1])
        self._decided[o.partner] = [o.xid, prev[1]]
        self._counts["aborted"] += 1
        self._events.append(Event("gossip_failed", self.id, max(self.t, 0), {
            "partner": o.partner, "reason": reason, "waited_s": round(now - o.at, 3)}))
        return self._repeat()

    def _repeat(self) -> list[FreeMessage]:
        """The current output again, with the decision just taken: the partner learns it one
        latency later instead of at the next tick (the same ỹ: nothing new is disclosed). On a
        lossy network it goes out in :attr:`copies` copies, so that a decision is wholly lost
        only with the small chance the bound charges to 1 − γ_min (docs/theory.md §13)."""
        self._counts["repeated"] += self.copies
        return [FreeOutput(self.id, self.t, _tup(self.y), self._decisions())] * self.copies

    def _decisions(self) -> tuple[tuple[int, int, int], ...]:
        return tuple((j, d, c) for j, (d, c) in sorted(self._decided.items()))
