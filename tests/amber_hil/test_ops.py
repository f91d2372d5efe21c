"""Ops over Zenoh: a server here, clients in other processes (loopback, free ports)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from amber_hil.ops.commands import CommandError, check_parameters, encode_command, parse_command
from amber_hil.ops.server import OpsServer
from amber_hil.ops.session import OpsConfigError, check_endpoint, check_timeout
from amber_hil.ops.state import STATE_DTYPE, decode_state, new_state

ROBOT = "testbot"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    srv = OpsServer(ROBOT, endpoint).start()
    yield srv
    srv.close()


def run_client(endpoint: str, body: str, timeout: float = 60.0) -> list:
    """Run an OpsClient in another Python process; `body` uses `client` and appends to `out`."""
    script = (
        textwrap.dedent(
            f"""
        import json, sys, time
        from amber_hil.ops.client import OpsClient
        out = []
        with OpsClient({endpoint!r}, {ROBOT!r}, timeout_s=5.0) as client:
        """
        )
        + textwrap.indent(textwrap.dedent(body), "    ")
        + "\nprint(json.dumps(out))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def drain(srv: OpsServer) -> list:
    out = []
    while (c := srv.poll_command()) is not None:
        out.append(c)
    return out


# ---------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "payload, problem",
    [
        (b"\xff\xfe", "not UTF-8 JSON"),
        (b"start", "not UTF-8 JSON"),
        (b'["start"]', "expected a JSON object"),
        (b'{"command": "start"}', "unknown field.*'command'.*allowed fields: cmd, params"),
        (b'{"params": {}}', "missing or non-string 'cmd'"),
        (b'{"cmd": "jump"}', "unknown command 'jump'; the commands are start, stop, estop, set"),
        (b'{"cmd": "start", "params": {"t_ss": 1}}', "'start' takes no parameters"),
        (b'{"cmd": "set"}', "needs a non-empty 'params'"),
        (b'{"cmd": "set", "params": {"speed": 1}}', "unknown parameter 'speed'.*step_length"),
        (
            b'{"cmd": "set", "params": {"step_length": 0.5}}',
            "step_length = 0.5 is out of range; allowed: a number from 0 to 0.2 m",
        ),
        (b'{"cmd": "set", "params": {"t_ss": 0.1}}', "t_ss = 0.1 is out of range; allowed: a number from 0.5 to 4 s"),
        (b'{"cmd": "set", "params": {"t_ds": "1"}}', "t_ds = '1' is not a number"),
        (b'{"cmd": "set", "params": {"stride_height": true}}', "stride_height = True is not a number"),
        (b'{"cmd": "set", "params": {"stride_height": NaN}}', "not finite"),
        (b'{"cmd": "set", "params": {"n_steps": 2.5}}', "n_steps = 2.5 is not an integer"),
        (b'{"cmd": "set", "params": {"n_steps": 1001}}', "allowed: an integer from 0 to 1000"),
        # one bad field rejects the whole command
        (b'{"cmd": "set", "params": {"step_length": 0.1, "t_ss": 9}}', "t_ss = 9.0 is out of range"),
    ],
)
def test_bad_commands_are_rejected_naming_the_problem(payload, problem):
    with pytest.raises(CommandError, match=problem):
        parse_command(payload)


def test_good_commands_parse():
    assert parse_command(b'{"cmd": "estop"}') == ("estop", {})
    name, params = parse_command(encode_command("set", {"step_length": 0.2, "n_steps": 12.0, "t_ds": 0.2}))
    assert name == "set" and params == {"step_length": 0.2, "n_steps": 12, "t_ds": 0.2}
    assert isinstance(params["n_steps"], int)


def test_endpoints_are_checked():
    assert check_endpoint("tcp/127.0.0.1:7447")
    for bad in ("127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:70000", "foo/bar:1"):
        with pytest.raises(OpsConfigError, match="endpoint"):
            check_endpoint(bad)
    with pytest.raises(OpsConfigError, match="robot name"):
        OpsServer("amber/3", "tcp/127.0.0.1:7447")


def test_check_parameters_is_the_servers_set_check():
    assert check_parameters({"n_steps": 4.0, "t_ss": 1}) == {"n_steps": 4, "t_ss": 1.0}
    for params in ({"step_length": 0.5}, {"speed": 1}, {"t_ss": "1"}, {"n_steps": 2.5}):
        with pytest.raises(CommandError) as direct:
            check_parameters(params)
        with pytest.raises(CommandError) as via_server:
            parse_command(encode_command("set", params))
        assert str(direct.value) == str(via_server.value)


def test_client_timeouts_are_checked_before_opening_a_session():
    assert check_timeout(0.5) == 0.5
    for bad in (0, -1, float("nan"), float("inf"), 1e9, True, "2"):
        with pytest.raises(OpsConfigError, match="timeout_s must be a number of seconds > 0"):
            check_timeout(bad)
    from amber_hil.ops.client import OpsClient

    with pytest.raises(OpsConfigError, match="timeout_s"):
        OpsClient(f"tcp/127.0.0.1:{free_port()}", ROBOT, timeout_s=-1)


def test_state_message_round_trips_and_refuses_wrong_sizes():
    msg = new_state()
    msg["t"], msg["mode"], msg["estop"] = 1.25, 3, 1
    msg["q"][:] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    state = decode_state(msg.tobytes())
    assert state["t"] == 1.25 and state["mode"] == 3 and state["estop"] == 1
    assert state["q"] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    assert STATE_DTYPE.itemsize == 114  # the packed layout documented in docs/ops.md
    with pytest.raises(ValueError, match="expected"):
        decode_state(msg.tobytes()[:-1])


def test_a_busy_queue_refuses_commands_but_never_an_estop(server):
    server.queue_size = 2
    body = """
    for name in ("start", "stop", "start", "estop"):
        r = client.command(name)
        out.append([r.ok, r.error])
    """
    replies = run_client(server.endpoint, body)
    assert [ok for ok, _ in replies] == [True, True, False, True]
    assert "busy" in replies[2][1]
    assert [c.name for c in drain(server)] == ["estop", "start", "stop"]


def test_the_command_queue_is_bounded_and_counts_what_it_refuses():
    srv = OpsServer(ROBOT, "tcp/127.0.0.1:7447", queue_size=4)  # not started: submit() is the cmd queryable's work
    replies = [srv.submit(encode_command("start")) for _ in range(10)]
    assert [r["ok"] for r in replies] == [True] * 4 + [False] * 6
    assert all("busy: 4 commands are waiting" in r["error"] for r in replies[4:])
    assert srv.refused_busy == 6 and srv.rejected == 6 and srv.accepted == 4
    assert len(drain(srv)) == 4
    assert srv.submit(encode_command("stop"))["ok"]  # room again once the loop took them


def test_estops_are_latched_never_refused_and_the_latest_always_reaches_the_loop():
    srv = OpsServer(ROBOT, "tcp/127.0.0.1:7447", queue_size=2)
    for _ in range(5):
        srv.submit(encode_command("start"))  # the queue is full
    estops = [srv.submit(encode_command("estop")) for _ in range(1000)]
    assert all(r["ok"] for r in estops)  # a full queue never refuses an e-stop, and 1000 cost no memory
    taken = srv.poll_command()
    assert taken.name == "estop" and taken.id == estops[-1]["id"]  # e-stops between two polls are one
    assert [c.name for c in drain(srv)] == ["start", "start"]


def test_concurrent_estops_are_never_lost():
    """Four threads send e-stops and starts while a loop thread polls: after the last e-stop is
    accepted, the loop's next poll returns it (the latch cannot lose the newest one)."""
    srv = OpsServer(ROBOT, "tcp/127.0.0.1:7447", queue_size=8)
    stop = threading.Event()
    delivered: list = []

    def loop():
        while not stop.is_set():
            c = srv.poll_command()
            if c is not None:
                delivered.append(c)

    def sender(results):
        for i in range(2000):
            results.append(srv.submit(encode_command("estop" if i % 3 else "start")))

    poller = threading.Thread(target=loop)
    poller.start()
    results = [[] for _ in range(4)]
    threads = [threading.Thread(target=sender, args=(r,)) for r in results]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    poller.join()
    delivered += drain(srv)
    replies = [r for rs in results for r in rs]
    estop_ids = [r["id"] for r in replies if r.get("cmd") == "estop"]
    assert len(estop_ids) == 4 * 1333  # every e-stop accepted (i % 3 != 0: 1333 of 2000 per thread)
    delivered_estops = [c.id for c in delivered if c.name == "estop"]
    assert delivered_estops and max(delivered_estops) == max(estop_ids)
    assert len(delivered_estops) <= len(estop_ids)
    starts = [r for r in replies if r.get("cmd") == "start" or "busy" in r.get("error", "")]
    assert len(starts) == 4 * 667 and srv.accepted + srv.refused_busy == len(replies)


# ---------------------------------------------------------------------------------- across processes
def test_status_query_is_answered_from_another_process(server):
    server.set_status({"mode": "STANDING", "steps_completed": 3})
    msg = new_state()
    msg["t"], msg["steps_completed"] = 2.5, 3
    server.publish_state(msg)
    (status,) = run_client(server.endpoint, "out.append(client.status())")
    assert status["robot"] == ROBOT
    assert status["status"] == {"mode": "STANDING", "steps_completed": 3}
    assert status["state"]["t"] == 2.5 and status["state"]["steps_completed"] == 3
    assert status["ops"]["commands_pending"] == 0


def test_start_stop_estop_and_set_are_delivered_estop_first(server):
    body = """
    for name, params in (("start", {}), ("set", {"step_length": 0.08, "t_ss": 1.2}), ("stop", {}), ("estop", {})):
        r = client.command(name, **params)
        out.append([r.ok, r.body.get("id")])
    """
    replies = run_client(server.endpoint, body)
    assert all(ok for ok, _ in replies)
    commands = drain(server)
    assert [c.name for c in commands] == ["estop", "start", "set", "stop"]
    assert commands[2].params == {"step_length": 0.08, "t_ss": 1.2}
    assert sorted(c.id for c in commands) == sorted(i for _, i in replies)
    assert server.poll_command() is None


def test_bad_commands_from_another_process_are_rejected_and_nothing_is_delivered(server):
    body = """
    r = client.command("jump"); out.append(r.error)
    r = client.command("set", speed=1.0); out.append(r.error)
    r = client.command("set", step_length=0.1, t_ss=99.0); out.append(r.error)
    r = client.send_raw(b"{not json"); out.append(r.error)
    r = client.send_raw(b'{"cmd": "estop", "now": true}'); out.append(r.error)
    out.append(client.status()["ops"])
    """
    *errors, ops = run_client(server.endpoint, body)
    assert "unknown command 'jump'" in errors[0]
    assert "unknown parameter 'speed'" in errors[1]
    assert "t_ss = 99.0 is out of range; allowed: a number from 0.5 to 4 s" in errors[2]
    assert "malformed command" in errors[3]
    assert "unknown field(s) 'now'" in errors[4]
    assert server.poll_command() is None
    assert ops["commands_rejected"] == 5 and ops["commands_accepted"] == 0
    assert ops["last_rejection"] == errors[4]


class StandInLoop(threading.Thread):
    """A realtime loop stand-in: absolute-deadline ticks at `rate_hz`, polls ops once per tick."""

    def __init__(self, server: OpsServer, rate_hz: float = 200.0, max_s: float = 30.0):
        super().__init__(daemon=True)
        self.server, self.period, self.max_ticks = server, 1.0 / rate_hz, int(max_s * rate_hz)
        self.stopped_by: str | None = None
        self.estop_seen_at: float | None = None
        self.ticks = 0
        self.running = threading.Event()

    def run(self) -> None:
        msg = new_state()
        deadline = time.monotonic()
        while self.ticks < self.max_ticks:
            self.ticks += 1
            command = self.server.poll_command()
            if command is not None and command.name == "estop":
                self.estop_seen_at = time.monotonic()
                self.stopped_by = "estop"
                msg["estop"] = 1
            msg["tick"], msg["t"] = self.ticks, self.ticks * self.period
            self.server.publish_state(msg)
            self.running.set()
            if self.stopped_by:
                # keep publishing a little so subscribers see the latched e-stop, then stop
                for _ in range(int(0.5 / self.period)):
                    time.sleep(self.period)
                    self.server.publish_state(msg)
                return
            deadline += self.period
            time.sleep(max(0.0, deadline - time.monotonic()))
        self.stopped_by = "timeout"


def test_estop_over_zenoh_from_another_process_stops_a_realtime_loop(server):
    loop = StandInLoop(server)
    loop.start()
    assert loop.running.wait(5)
    # The other process watches state, sends the e-stop, and waits to see the latched flag published.
    body = """
    seen = []
    client.subscribe_state(seen.append)
    time.sleep(0.5)  # subscriber warm-up (docs/design.md §8)
    before = len(seen)
    sent = time.monotonic()
    r = client.command("estop")
    out.append([r.ok, r.error, sent, before])
    end = time.monotonic() + 5
    while time.monotonic() < end and not any(s["estop"] for s in seen):
        time.sleep(0.01)
    out.append([s["estop"] for s in seen][-1])
    """
    (ok, error, sent, samples_before), last_estop_flag = run_client(server.endpoint, body)
    loop.join(10)
    assert ok, error
    assert loop.stopped_by == "estop"
    assert samples_before > 10  # the 200 Hz loop's state reached the other process (published at ~100 Hz)
    assert last_estop_flag == 1
    # Functional bound, not a speed target: the loop took it within a second of it being sent.
    assert 0.0 <= loop.estop_seen_at - sent < 1.0


def test_state_publisher_is_rate_limited_to_about_100_hz(server):
    loop = StandInLoop(server, rate_hz=400.0, max_s=3.0)
    loop.start()
    assert loop.running.wait(5)
    body = """
    seen = []
    client.subscribe_state(seen.append)
    time.sleep(0.5)
    n0 = len(seen); time.sleep(1.0); out.append(len(seen) - n0)
    out.append(len({s["tick"] for s in seen}) == len(seen))
    """
    count, distinct = run_client(server.endpoint, body)
    loop.join(10)
    assert 10 < count <= 110  # the loop offers 400 states/s; the publisher sends at most ~100 of them
    assert distinct  # each sample is a new state, never a repeat
