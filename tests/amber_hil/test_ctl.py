"""`amber-hil ctl` as an operator runs it: a separate process against an OpsServer here."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from amber_hil.ops.server import OpsServer

ROBOT = "ctlbot"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "import sys; from amber_hil.cli import main; sys.exit(main())", "ctl", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture
def server():
    srv = OpsServer(ROBOT, f"tcp/127.0.0.1:{free_port()}").start()
    yield srv
    srv.close()


def test_status_prints_the_robot_status(server):
    server.set_status({"mode": "WALKING"})
    done = ctl("--endpoint", server.endpoint, "--robot", ROBOT, "status")
    assert done.returncode == 0, done.stderr
    status = json.loads(done.stdout)
    assert status["robot"] == ROBOT and status["status"] == {"mode": "WALKING"}


@pytest.mark.parametrize("action", ["start", "stop", "estop"])
def test_commands_are_accepted_and_delivered(server, action):
    done = ctl("--endpoint", server.endpoint, "--robot", ROBOT, action)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["ok"] is True
    command = server.poll_command()
    assert command is not None and command.name == action and command.params == {}
    assert server.poll_command() is None


def test_set_sends_typed_gait_parameters(server):
    done = ctl("--endpoint", server.endpoint, "--robot", ROBOT, "set", "step_length=0.12", "n_steps=20", "t_ds=0.4")
    assert done.returncode == 0, done.stderr
    command = server.poll_command()
    assert command.name == "set"
    assert command.params == {"step_length": 0.12, "n_steps": 20, "t_ds": 0.4}


BAD_SETS = [
    (["step_length=0.5"], "step_length = 0.5 is out of range; allowed: a number from 0 to 0.2 m"),
    (["stride_height=-0.01"], "stride_height = -0.01 is out of range; allowed: a number from 0 to 0.1 m"),
    (["speed=1"], "unknown parameter 'speed'"),
    (["t_ss=fast"], "t_ss = 'fast' is not a number"),
    (["t_ss=1.0", "n_steps=3.5"], "n_steps = 3.5 is not an integer"),
    (["t_ds=NaN"], "t_ds = nan is not finite"),
]


@pytest.mark.parametrize("assignments, reason", BAD_SETS)
def test_bad_set_is_rejected_exit_1_with_the_reason_and_changes_nothing(server, assignments, reason):
    done = ctl("--endpoint", server.endpoint, "--robot", ROBOT, "set", *assignments)
    assert done.returncode == 1
    assert "rejected" in done.stderr and reason in done.stderr
    assert server.poll_command() is None


@pytest.mark.parametrize("assignments, reason", BAD_SETS)
def test_bad_set_is_rejected_before_connecting_with_the_servers_text(assignments, reason):
    # Nothing listens here: a ctl that connected first would wait out the timeout and say so.
    done = ctl("--endpoint", f"tcp/127.0.0.1:{free_port()}", "--timeout", "30", "set", *assignments)
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip() == f"amber-hil ctl: rejected: {_server_text(assignments)}"
    assert reason in done.stderr and "nothing is listening" not in done.stderr


def _server_text(assignments: list[str]) -> str:
    """What the server replies to the same `set` (its own validation, called directly)."""
    from amber_hil.cli.ctl import parse_assignments
    from amber_hil.ops.commands import CommandError, encode_command, parse_command

    with pytest.raises(CommandError) as caught:
        parse_command(encode_command("set", parse_assignments(assignments)))
    return str(caught.value)


@pytest.mark.parametrize("timeout", ["-1", "0", "nan", "inf", "1e9"])
def test_bad_timeout_is_a_usage_error(timeout):
    done = ctl("--endpoint", f"tcp/127.0.0.1:{free_port()}", "--timeout", timeout, "status")
    assert done.returncode == 2
    assert done.stderr.strip().startswith("amber-hil ctl: --timeout must be a number of seconds > 0 and <= 3600, got")


@pytest.mark.parametrize(
    "args, message",
    [
        (["set"], "set needs at least one K=V"),
        (["set", "step_length"], "expected K=V, got 'step_length'"),
        (["set", "t_ss=1", "t_ss=2"], "given twice"),
        (["start", "t_ss=1"], "start takes no K=V"),
    ],
)
def test_usage_errors_exit_2(server, args, message):
    done = ctl("--endpoint", server.endpoint, "--robot", ROBOT, *args)
    assert done.returncode == 2 and message in done.stderr
    assert server.poll_command() is None


def test_unknown_action_is_a_usage_error():
    done = ctl("jump")
    assert done.returncode == 2 and "invalid choice: 'jump'" in done.stderr


def test_nothing_listening_at_the_endpoint_exits_2_with_a_clear_message():
    done = ctl("--endpoint", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1", "status")
    assert done.returncode == 2
    assert "nothing is listening at tcp/127.0.0.1:" in done.stderr


def test_wrong_robot_name_exits_2_naming_the_key(server):
    done = ctl("--endpoint", server.endpoint, "--robot", "other", "estop")
    assert done.returncode == 2
    assert "no answer on amber/other/cmd" in done.stderr
    assert server.poll_command() is None


def test_malformed_endpoint_exits_2():
    done = ctl("--endpoint", "localhost:7447", "status")
    assert done.returncode == 2 and "not a Zenoh locator" in done.stderr
