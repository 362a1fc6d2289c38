"""What a solve may spend: wall-clock seconds, or work units that repeat on any machine.

Every step of the solver asks `now()` where it used to ask the wall clock, and compares it
with deadlines it computed as `now() + share`. In time mode `now()` is `time.perf_counter()`.
Under a work limit it is the work charged so far (`charge`), in units that depend only on the
data and the steps taken, so the same limit takes the same steps and gives the same sets
under any load; the wall-clock limit stays a cap. Once the cap is reached or a stop is
requested (`request_stop`), `now()` is +inf: every deadline has passed, every loop ends at its
next check, and `stopped_by` says why. A step foreseen to end past the cap is skipped
(`capped`), and the solve's status is then time_limit too.

A work unit is 10^6 array elements touched by NumPy, or ~3,300 graph elements of a min cut:
about 1-4 ms of CPU here (0.25 ms where small min cuts dominate, 3-4 ms with cuts on 1M
elements), a figure to size a budget by, not a promise about time.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

log = logging.getLogger("ers.solver")

ELEMENTS_PER_UNIT = 1e6  # array elements touched per work unit
CUT_ELEMENT_COST = 300.0  # a min cut's graph element costs this many array elements
PROGRESS_SECONDS = 5.0  # a long solve says how far it is this often (configs: progress_seconds)

_STOP = threading.Event()
_local = threading.local()


def request_stop() -> None:
    """Ask every solve of this process to stop at its next check (a signal handler or another
    thread may call it); the sets found so far are returned with their bounds, status
    `time_limit`. Solves started later stop at once too, until `clear_stop()`."""
    _STOP.set()


def clear_stop() -> None:
    _STOP.clear()


class Budget:
    """One solve's budget: `time_limit` seconds of wall clock, and `work_limit` units if given."""

    def __init__(self, time_limit: float, work_limit: float | None = None, label: str = "",
                 progress=None, started: float | None = None,
                 every: float = PROGRESS_SECONDS):
        self.t0 = time.perf_counter() if started is None else started
        self.wall_end = self.t0 + float(time_limit)
        self.work_limit = None if work_limit is None else float(work_limit)
        self.work = 0.0
        self.stopped_by: str | None = None  # time_limit | work_limit | interrupted
        # the wall-clock cap refused a step under a work limit: the step was skipped and the
        # solve went on, so what it did depended on the load (its status says time_limit)
        self.capped = False
        self.label = label
        self.progress = progress  # callable(dict) or None: the library's callback
        self.every = every
        self._said = time.perf_counter()
        self.bound = -np.inf
        self.incumbent = np.inf

    @property
    def by_work(self) -> bool:
        return self.work_limit is not None

    @property
    def limit(self) -> float:
        """The budget in clock units: seconds, or work units."""
        return self.work_limit if self.by_work else self.wall_end - self.t0

    def start(self) -> float:
        """`now()` at the start (deadlines are this plus shares of `limit`)."""
        return 0.0 if self.by_work else self.t0

    def now(self) -> float:
        if _STOP.is_set():
            self.stopped_by = "interrupted"
            return np.inf
        wall = time.perf_counter()
        if self.by_work:
            if wall > self.wall_end or self.stopped_by == "time_limit":
                self.stopped_by = "time_limit"
                return np.inf
            if self.work >= self.work_limit:
                self.stopped_by = self.stopped_by or "work_limit"
            return self.work
        return wall

    def charge(self, units: float) -> None:
        self.work += units

    def out_of_time(self) -> bool:
        """Whether the wall-clock cap has passed or a stop was requested: a step that can be
        abandoned midway (a min cut in the cut server) is then abandoned."""
        return bool(self.now() == np.inf or time.perf_counter() > self.wall_end)

    def fits(self, deadline: float, seconds: float, work: float) -> bool:
        """Whether a step of about `seconds` (wall, guessed) and `work` units ends before
        `deadline`, and, under a work limit, before the wall-clock cap. A step the cap refuses
        is skipped and the solve goes on under its work budget (and the cap), `capped`: the
        load then decided what ran, and the solve's status says so (time_limit). Ending the
        solve there instead, as until session 7, left lane keeping at alpha 0.2 with its
        separable bound (gap 55% against 23%) when one min cut, foreseen at 4 s under load,
        did not fit in the 13 s left of a 30 s cap."""
        if self.by_work:
            if time.perf_counter() + seconds > self.wall_end:
                self.capped = True
                return False
            return self.now() + work <= deadline
        return self.now() + seconds <= deadline

    def report(self, bound: float | None = None, incumbent: float | None = None) -> None:
        """Record the best bound and set size known; say them every PROGRESS_SECONDS."""
        if bound is not None and bound > self.bound:
            self.bound = float(bound)
        if incumbent is not None and incumbent < self.incumbent:
            self.incumbent = float(incumbent)
        wall = time.perf_counter()
        if wall - self._said < self.every:
            return
        self._said = wall
        info = {"label": self.label, "seconds": wall - self.t0, "work": self.work,
                "bound": self.bound, "incumbent": self.incumbent}
        if self.progress is not None:
            self.progress(info)
        if np.isfinite(self.bound) and np.isfinite(self.incumbent) and self.incumbent > 0:
            where = (f"bound {self.bound:.4g} (gap "
                     f"{100 * max(self.incumbent - self.bound, 0.0) / self.incumbent:.2g}%)")
        else:
            where = "no bound yet"
        log.info("%s: %.1f s, work %.0f, best set %.4g, %s", self.label, info["seconds"],
                 self.work, self.incumbent, where)


class _Unlimited(Budget):
    """No solve running (a heuristic called on its own): the wall clock, no cap."""

    def __init__(self):
        super().__init__(np.inf)

    def report(self, bound=None, incumbent=None) -> None:
        return None


_NONE = _Unlimited()


def current() -> Budget:
    return getattr(_local, "budget", None) or _NONE


class active:
    """`with active(budget):` makes it the budget every step of this thread charges."""

    def __init__(self, budget: Budget):
        self.budget = budget

    def __enter__(self) -> Budget:
        self.saved = getattr(_local, "budget", None)
        _local.budget = self.budget
        return self.budget

    def __exit__(self, *exc) -> None:
        _local.budget = self.saved


def now() -> float:
    return current().now()


UNITS_PER_SECOND = 1000.0  # what a share given in seconds becomes under a work limit


def span(seconds: float) -> float:
    """A duration the solver states in seconds (a per-cell cap, a margin), in clock units."""
    return seconds * UNITS_PER_SECOND if current().by_work else seconds


def charge_elements(count: float) -> None:
    """Charge NumPy work: `count` array elements touched."""
    b = current()
    b.work += count / ELEMENTS_PER_UNIT


def cut_units(elements: float) -> float:
    """The work units a min cut on a graph of `elements` nodes and arcs is charged."""
    return elements * CUT_ELEMENT_COST / ELEMENTS_PER_UNIT
