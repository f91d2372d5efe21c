"""The run's verdict: OK or FAILED, with the reason in words (docs/design.md §6, "Verdict").

One rule for `amber-hil sim` and `amber-hil run`, from what the loop itself knows (the robot has no
plant report): a run is OK only when it ended because it was done ("completed"), without a fall and
without a fault, and every requested step was seen landing by the loop's own contact estimate. A
gait that ran out on the clock while the estimate saw fewer landings is not a walk: it fails, saying
how many steps were requested, seen and planned (passed in the gait schedule).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StepCount:
    """Steps of one run: asked for, seen landing (contact estimate), passed in the gait schedule."""

    requested: int
    seen: int
    planned: int

    def text(self) -> str:
        return f"{self.seen} of {self.requested} requested steps seen landing, {self.planned} planned by the gait"


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str


def verdict(
    *,
    stopped_by: str | None,
    fell: bool,
    fall_reason: str | None,
    faults: list[str],
    steps: StepCount,
) -> Verdict:
    """OK only if completed, no fall, no fault and `steps.seen >= steps.requested`; else the first
    reason that fails it (the order a reader needs: what ended the run, then what is missing)."""
    if fell:
        return Verdict(False, f"fell: {fall_reason or 'reason not given'}")
    if stopped_by != "completed":
        first = f"; first fault: {faults[0]}" if faults else ""
        return Verdict(False, f"stopped by {stopped_by or 'nothing (not finished)'}{first}")
    if faults:
        return Verdict(False, f"{len(faults)} fault(s); first: {faults[0]}")
    if steps.seen < steps.requested:
        return Verdict(False, f"only {steps.text()}")
    if steps.requested == 0:
        return Verdict(True, "completed, no steps requested")
    return Verdict(True, f"completed: {steps.text()}")
