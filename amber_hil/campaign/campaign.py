"""Schedule the campaign over an executor: every (case, controller) walk of the table, and the
searches' walks, each search submitting its next walk when its last one ends.

All walks are independent, so the pool is kept full: the table's walks are submitted at once, and
the searches' first walks with them. A walk that raises (a case that cannot start: a bug, not a
fall) is recorded as an error for its row and the campaign goes on.
"""

from __future__ import annotations

import concurrent.futures as cf
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from amber_hil.campaign.cases import Case
from amber_hil.campaign.runner import Job, describe_end, walk
from amber_hil.campaign.search import Search

CONTROLLERS = ("unified", "sequential")


@dataclass
class CampaignResult:
    cases: list[Case]
    controllers: tuple[str, ...]
    steps: int
    rows: dict[tuple[str, str], dict[str, float]] = field(default_factory=dict)  # (case key, controller)
    errors: dict[tuple[str, str], str] = field(default_factory=dict)
    searches: list[Search] = field(default_factory=list)
    wall_s: float = 0.0
    where: str = ""


def _say(text: str) -> None:
    print(f"amber-hil bench robustness: {text}", file=sys.stderr, flush=True)


def run_campaign(
    cases: list[Case],
    executor: cf.Executor,
    *,
    steps: int,
    controllers: tuple[str, ...] = CONTROLLERS,
    searches: list[Search] = (),
    seed: int = 0,
    duration_s: float | None = None,
    where: str = "",
    say: Callable[[str], None] = _say,
    walk_fn: Callable[[Job], dict[str, float]] = walk,
) -> CampaignResult:
    result = CampaignResult(list(cases), tuple(controllers), steps, searches=list(searches), where=where)
    pending: dict[cf.Future, tuple] = {}
    total = [0]
    t0 = time.perf_counter()

    def submit(entry: tuple, job: Job) -> None:
        pending[executor.submit(walk_fn, job)] = (entry, job)
        total[0] += 1

    for case in cases:
        for controller in controllers:
            submit(("row",), Job(case, controller, steps, seed, duration_s))
    for s in result.searches:
        value = s.next_value()
        if value is not None:
            submit(("search", s, value), Job(s.make(value), s.controller, steps, seed, duration_s))
    done_count = 0
    try:
        while pending:
            done, _ = cf.wait(list(pending), return_when=cf.FIRST_COMPLETED)
            for future in done:
                entry, job = pending.pop(future)
                done_count += 1
                key = (job.case.key, job.controller)
                try:
                    r = future.result()
                except Exception as exc:  # the case could not run: its row says why, the others go on
                    text = f"{type(exc).__name__}: {exc}"
                    if entry[0] == "row":
                        result.errors[key] = text
                    else:
                        entry[1].error = text
                    say(f"[{done_count}/{total[0]}] {job.case.name}, {job.controller}: ERROR {text}")
                    continue
                say(
                    f"[{done_count}/{total[0]}] {job.case.name}, {job.controller}: {describe_end(r, steps)}, "
                    f"{int(r['steps'])}/{steps} steps ({r['wall_s']:.0f} s wall)"
                )
                if entry[0] == "row":
                    result.rows[key] = r
                    continue
                s, value = entry[1], entry[2]
                s.record(value, bool(r["survived"]))
                nxt = s.next_value()
                if nxt is not None:
                    submit(("search", s, nxt), Job(s.make(nxt), s.controller, steps, seed, duration_s))
    finally:
        for future in pending:
            future.cancel()
    result.wall_s = time.perf_counter() - t0
    return result
