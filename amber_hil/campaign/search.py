"""The largest disturbance a controller survives: bisection between a value it is expected to
survive (no push, the nominal mass) and a far bound, a fixed number of walks.

Survival need not be monotonic in the disturbance (a push may help at one size and not another);
bisection then finds *a* boundary, and the result says only what was walked: the most extreme value
that survived and the mildest that did not, never an interpolation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from amber_hil.campaign.cases import PAPER_TIMING, Case, GaitTiming, mass_case, push_cases

# Far bounds of the searches: well past the aims (pushes of 8 N·s, mass ×0.8-×1.2).
MASS_UP_BOUND = 1.6
MASS_DOWN_BOUND = 0.5
PUSH_BOUND_NS = 20.0


@dataclass
class Search:
    """One bisection for one controller; `next_value()` is the next walk, None when it is done."""

    key: str
    name: str
    unit: str
    controller: str
    make: Callable[[float], Case]
    start: float  # the value expected to be survived (not walked here: the table's nominal row is)
    bound: float
    iterations: int
    probes: list[tuple[float, bool]] = field(default_factory=list)
    error: str | None = None

    def _bracket(self) -> tuple[float, float]:
        lo, hi = self.start, self.bound
        for value, survived in self.probes:
            if survived:
                lo = value
            else:
                hi = value
        return lo, hi

    def next_value(self) -> float | None:
        if self.error is not None or len(self.probes) >= self.iterations:
            return None
        lo, hi = self._bracket()
        return round(0.5 * (lo + hi), 6)

    def record(self, value: float, survived: bool) -> None:
        self.probes.append((value, survived))

    def _distance(self, value: float) -> float:
        return abs(value - self.start)

    @property
    def extreme_survived(self) -> float | None:
        """The value furthest from `start` that was walked and survived (None: none survived)."""
        ok = [v for v, s in self.probes if s]
        return max(ok, key=self._distance) if ok else None

    @property
    def mildest_fell(self) -> float | None:
        """The value closest to `start` that was walked and did not survive (None: all survived)."""
        bad = [v for v, s in self.probes if not s]
        return min(bad, key=self._distance) if bad else None


def searches(controllers: tuple[str, ...], iterations: int, timing: GaitTiming = PAPER_TIMING) -> list[Search]:
    """The campaign's bisections: mass up and down, and each push case's impulse in its direction."""
    out: list[Search] = []
    if iterations <= 0:
        return out
    for controller in controllers:
        out.append(Search("mass_up", "mass, heavier", "×", controller, mass_case, 1.0, MASS_UP_BOUND, iterations))
        out.append(Search("mass_down", "mass, lighter", "×", controller, mass_case, 1.0, MASS_DOWN_BOUND, iterations))
        for case in push_cases(timing):
            sign = 1.0 if case.push_ns > 0 else -1.0
            out.append(
                Search(
                    case.key,
                    f"push {'forward' if sign > 0 else 'backward'}, {case.phase}",
                    "N·s",
                    controller,
                    case.with_push,
                    0.0,
                    sign * PUSH_BOUND_NS,
                    iterations,
                )
            )
    return out
