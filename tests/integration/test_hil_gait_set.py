"""Operator gait sets reach the walk: a lockstep run on the virtual bus with an OpsServer on a free
loopback port; an OpsClient sets the gait while the robot stands waiting for `start`, starts the walk,
and sends another set mid-walk, which must be held, never applied during the walk."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from amber_hil.config import load_robot
from amber_hil.loop.options import RunOptions, validate
from amber_hil.loop.session import Session
from amber_hil.ops.client import OpsClient
from amber_hil.robot.model_terms import ModelTerms, compute_terms


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_status(client: OpsClient, predicate, timeout_s: float, what: str) -> dict:
    end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < end:
        try:
            last = client.status().get("status") or {}
        except Exception:  # noqa: BLE001 (the server may not answer yet)
            last = None
        if last and predicate(last):
            return last
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; last status {last}")


def _sole_gap_m(q: np.ndarray) -> float:
    robot = load_robot()
    terms = ModelTerms.empty(robot)
    compute_terms(robot, robot.new_data(), q, np.zeros(robot.model.nv), terms)
    return float(terms.sole_pose["left"][0] - terms.sole_pose["right"][0])


def test_a_set_before_start_is_applied_and_a_set_mid_walk_is_held():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    options = validate(
        RunOptions(bus="virtual", controller="unified", steps=10, mode="lockstep", ops_endpoint=endpoint)
    )
    captured = {}

    def wait_for_operator(parts):
        # A sim run walks on its own; here the walk waits for the operator's start as `run` does.
        parts.loop.wait_for_start = True
        parts.loop.start_requested = False
        captured["loop"] = parts.loop

    session = Session(options, on_parts=wait_for_operator)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("code", session.run()), daemon=True)
    thread.start()
    client = None
    try:
        deadline = time.monotonic() + 30
        while client is None:
            try:
                client = OpsClient(endpoint, "amber3", timeout_s=2.0)
            except Exception:  # noqa: BLE001 (the server starts with the run)
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        _wait_status(client, lambda s: s.get("waiting_for_start"), 60, "STANDING, waiting for start")
        reply = client.command("set", n_steps=1, step_length=0.05)
        assert reply.ok, reply.error
        applied = _wait_status(
            client, lambda s: any(e["status"] == "applied" for e in s.get("gait_sets", [])), 30, "the set to be applied"
        )
        assert applied["mode"] == "STANDING" and applied["steps_requested"] == 1
        assert client.command("start").ok
        _wait_status(client, lambda s: s.get("mode") == "WALKING", 30, "WALKING")
        reply = client.command("set", step_length=0.08)
        assert reply.ok, reply.error
        thread.join(120)
        assert not thread.is_alive(), "the run did not end"
    finally:
        if client is not None:
            client.close()
    s = session.summary_dict
    assert result["code"] == 0, (s["faults"], s["stopped_by"])
    assert s["stopped_by"] == "completed" and not s["fell"]
    assert s["steps_requested"] == 1 and s["steps_completed"] == 1
    first, second = s["gait_sets"]
    assert first["status"] == "applied" and first["params"] == {"n_steps": 1, "step_length": 0.05}
    assert first["mode_received"] == "STANDING" and first["rebuild_ms"] > 0
    walk_start = next(m["t"] for m in s["modes"] if m["to"] == "WALKING")
    assert first["t_applied"] < walk_start
    assert second["status"] == "held" and second["mode_received"] == "WALKING"
    assert "not applied" in second["reason"] and "t_applied" not in second
    # The walk ran the set gait, not the mid-walk one nor the default 0.10 m.
    assert s["gait"]["step_length"] == 0.05 and s["gait"]["n_steps"] == 1
    assert _sole_gap_m(captured["loop"].state.q) == pytest.approx(0.05, abs=0.015)


def test_a_set_in_fault_is_refused_with_the_reason_and_changes_nothing():
    import numpy as np

    from amber_hil.loop import hil_loop
    from amber_hil.loop.modes import Mode
    from amber_hil.loop.observer import Observer
    from amber_hil.ops.commands import Command

    class Loop(hil_loop.HilLoop):
        def __init__(self):  # only what _gait_set touches
            self.modes = hil_loop.ModeMachine()
            self.modes.fault("test", 0.0)
            self.gait_sets, self.ops = [], None
            self.observer = Observer(None, None, 0.001, np.zeros(2))

    loop = Loop()
    assert loop.modes.mode is Mode.FAULT
    loop._gait_set(Command("set", {"step_length": 0.05}, id=3), 1.25)
    (entry,) = loop.gait_sets
    assert entry.status.value == "refused" and "FAULT" in entry.reason and entry.t_received == 1.25
