"""Progress of a long threshold solve: operator applications done, projected, time left.

A solve counts its operator applications (`tick`) and the eigen-solves it still plans
(`plan`); the remaining time is the time per application times the applications still
projected (the mean applications per eigen-solve so far, times the solves still planned). The
time per application is the mean over the last `RATE_WINDOW` applications once there are that
many (the first applications of each compiled program include its compilation, which an
all-time mean would carry to the end), else the mean since the start. The
callback gets a `ThresholdProgress` at most every `every` seconds, and once at the end of each
stage.

A solve that reports its residual after each application (`residual`) is projected from the
residual's own decay instead: the decades still to go at the rate of its last few (a Krylov
solve's residual falls about geometrically); a caller that knows the sizes of the solves to
come says so in applications (`expect`), in place of the mean per solve.
"""

from __future__ import annotations

import collections
import math
import sys
import time
from typing import NamedTuple

from .._errors import InputError

#: seconds between two progress reports (at most one per interval).
PROGRESS_EVERY = 2.0
#: applications over which the time per application is averaged.
RATE_WINDOW = 16
#: a solve's residual decay projects its end from this many applications on, and at most
#: `DECAY_CAP` times the applications expected for it (a Krylov residual may stall before
#: it falls)
DECAY_MIN = 4
DECAY_CAP = 2.0
#: residuals over which the decay is measured (the last ones: a Krylov residual falls
#: faster once the Ritz values near the Perron value have separated)
DECAY_WINDOW = 8


class ThresholdProgress(NamedTuple):
    """One progress report of a threshold solve.

    - `stage`: what runs now (`"factorisation"`, `"eigen-solve"`, `"root find"`, `"verify"`,
      `"scan"`).
    - `applications`: operator applications so far; `projected`: the projected total.
    - `solves`: eigen-solves finished; `elapsed`: seconds since the start.
    - `remaining`: estimated seconds left (`None` before the first application).
    """

    stage: str
    applications: int
    projected: int
    solves: int
    elapsed: float
    remaining: float | None

    def line(self, label: str = "threshold") -> str:
        left = "estimating" if self.remaining is None else f"about {_dur(self.remaining)} left"
        return (
            f"{label}: {self.stage}, {self.applications}/{self.projected} operator applications, "
            f"{self.solves} eigen-solve(s), {_dur(self.elapsed)} elapsed, {left}"
        )


def _dur(s: float) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def stderr_printer(label: str = "threshold"):
    """A callback that prints each report as one line on stderr."""

    def show(p: ThresholdProgress) -> None:
        print(p.line(label), file=sys.stderr, flush=True)

    return show


class Tracker:
    """Counts applications and solves; calls `callback` (or nothing when it is `None`)."""

    def __init__(self, callback=None, per_solve: int = 21, every: float | None = None):
        if callback is True:
            callback = stderr_printer()
        if not (callback is None or callback is False or callable(callback)):
            raise InputError(
                f"progress must be None, True, False or a callable, got {type(callback).__name__}"
            )
        self.callback = callback or None
        self.every = float(PROGRESS_EVERY if every is None else every)
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.applications = 0
        self.solves = 0
        self.solve_apps = 0  # applications inside finished solves
        self.default_per_solve = int(per_solve)
        self.planned = 0  # solves still planned after the current one
        self.stage_name = "eigen-solve"
        self.ticks: collections.deque = collections.deque(maxlen=RATE_WINDOW + 1)
        self.first_residual = None  # the last (applications, log10 residual) of the solve
        self.current_left = None  # applications the residual's decay projects for it
        self.after = None  # applications expected after the current solve (`expect`)
        self.current_expected = None  # ... and in it

    @property
    def enabled(self) -> bool:
        return self.callback is not None

    def wrap(self, apply):
        """`apply` that counts itself."""
        if self.callback is None:
            return apply

        def counted(x):
            y = apply(x)
            self.tick()
            return y

        return counted

    def stage(self, name: str, planned: int | None = None) -> None:
        self.stage_name = name
        if planned is not None:
            self.planned = int(planned)
        self.report(force=True)

    def solve_done(self, planned: int | None = None) -> None:
        """One eigen-solve finished; `planned`: the solves still planned after it (default:
        one fewer than before)."""
        self.solves += 1
        self.solve_apps = self.applications
        self.planned = max(0, self.planned - 1) if planned is None else int(planned)
        self.first_residual = self.current_left = self.current_expected = None
        self.report()

    def expect(self, after: float | None, current: float | None = None) -> None:
        """The applications expected after the current solve, and in it (`current`, until its
        residuals say more); `None`: the mean per solve times the solves planned."""
        self.after = None if after is None else max(0.0, float(after))
        self.current_expected = None if current is None else max(0.0, float(current))

    def residual(self, est: float, tol: float) -> None:
        """The current solve's residual `est` after its latest application, and its target
        `tol`: the solve's remaining applications are projected from the decay so far."""
        if not (est > 0.0 and tol > 0.0 and math.isfinite(est)):
            return
        here = (self.applications, math.log10(est))
        if self.first_residual is None:
            self.first_residual = collections.deque(maxlen=DECAY_WINDOW)
        self.first_residual.append(here)
        (a0, l0), (a1, l1) = self.first_residual[0], here
        if a1 - a0 >= DECAY_MIN and l1 < l0:
            left = max(0.0, (l1 - math.log10(tol)) * (a1 - a0) / (l0 - l1))
            if self.current_expected is not None:  # a residual that stalls at first
                left = min(left, DECAY_CAP * self.current_expected)
            self.current_left = left

    def tick(self, k: int = 1) -> None:
        self.applications += k
        self.ticks.append((time.perf_counter(), self.applications))
        self.report()

    def per_application(self) -> float:
        """Seconds per application: over the last `RATE_WINDOW` ones, or since the start."""
        if len(self.ticks) == self.ticks.maxlen:
            (t0, a0), (t1, a1) = self.ticks[0], self.ticks[-1]
            if a1 > a0:
                return (t1 - t0) / (a1 - a0)
        return (time.perf_counter() - self.t0) / self.applications

    def projected(self) -> int:
        per = self.solve_apps / self.solves if self.solves else self.default_per_solve
        current = max(0, per - (self.applications - self.solve_apps))
        if self.current_left is not None:
            current = self.current_left
        elif self.current_expected is not None:
            current = max(0.0, self.current_expected - (self.applications - self.solve_apps))
        later = self.planned * per if self.after is None else self.after
        return int(round(self.applications + current + later))

    def snapshot(self) -> ThresholdProgress:
        now = time.perf_counter()
        el = now - self.t0
        proj = max(self.projected(), self.applications)
        rem = None
        if self.applications:
            rem = self.per_application() * (proj - self.applications)
        return ThresholdProgress(self.stage_name, self.applications, proj, self.solves, el, rem)

    def report(self, force: bool = False) -> None:
        """Call back if `every` seconds passed since the last report; `force` (a new stage)
        reports at once, but only once the solve has run for `every` seconds (a short solve
        says nothing)."""
        if self.callback is None:
            return
        now = time.perf_counter()
        if now - self.t0 < self.every or (not force and now - self.last < self.every):
            return
        self.last = now
        self.callback(self.snapshot())
