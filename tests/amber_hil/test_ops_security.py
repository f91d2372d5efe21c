"""Ops security: only an operator with a certificate of the lab CA, listed in [ops], drives the robot.

The robot (an OpsServer here, or a whole `amber-hil sim`) listens on tls/ with certificates made by
deploy/make-certs.sh. Clients run in other processes, from another address: in a network namespace
the test makes (a veth pair, the robot on 10.x.y.1, the client on 10.x.y.2; needs root and `ip`), or,
where that cannot be made, from the same host to a second loopback address (127.0.0.2). Nothing here
asserts a duration: waits are generous bounds, the outcome is what is checked.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from amber_hil.cli import main
from amber_hil.ops.client import OpsClient, OpsConnectionError
from amber_hil.ops.security import OpsSecurityError, access_control, load_operator_file
from amber_hil.ops.server import OpsServer
from amber_hil.ops.state import new_state
from amber_hil.schema.ops import OpsSection

REPO = Path(__file__).resolve().parents[2]
MAKE_CERTS = REPO / "deploy" / "make-certs.sh"
ROBOT = "secbot"
CLI = [sys.executable, "-c", "import sys; from amber_hil.cli import main; sys.exit(main(sys.argv[1:]))"]


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def run(args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, check=False, **kwargs)


# ------------------------------------------------------------------------------ the other address
@dataclass(frozen=True)
class Network:
    robot_host: str  # where the robot listens
    prefix: tuple[str, ...]  # prepended to a client's command: runs it at the other address
    how: str


def _make_netns() -> tuple[Network, list[list[str]]] | None:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return None
    tag = f"{os.getpid() % 100000}"
    ns, veth, peer = f"amberops{tag}", f"amo{tag}a", f"amo{tag}b"
    used = run(["ip", "-4", "-o", "addr"]).stdout
    for _ in range(50):
        net = f"10.{random.randint(64, 250)}.{random.randint(0, 255)}"
        if f" {net}." not in used:
            break
    steps = [
        ["ip", "netns", "add", ns],
        ["ip", "link", "add", veth, "type", "veth", "peer", "name", peer],
        ["ip", "link", "set", peer, "netns", ns],
        ["ip", "addr", "add", f"{net}.1/30", "dev", veth],
        ["ip", "link", "set", veth, "up"],
        ["ip", "netns", "exec", ns, "ip", "addr", "add", f"{net}.2/30", "dev", peer],
        ["ip", "netns", "exec", ns, "ip", "link", "set", peer, "up"],
        ["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"],
    ]
    undo = [["ip", "link", "del", veth], ["ip", "netns", "del", ns]]
    for step in steps:
        if run(step).returncode != 0:
            for u in undo:
                run(u)
            return None
    return Network(f"{net}.1", ("ip", "netns", "exec", ns), f"network namespace {ns}, {net}.2 -> {net}.1"), undo


@pytest.fixture(scope="module")
def network():
    made = _make_netns()
    if made is None:  # not root, or no netns here: the same host, to a second loopback address
        yield Network("127.0.0.2", (), "loopback, 127.0.0.1 -> 127.0.0.2")
        return
    net, undo = made
    try:
        yield net
    finally:
        for u in undo:
            run(u)


# ------------------------------------------------------------------------------ certificates
@dataclass(frozen=True)
class Certs:
    lab: Path  # deploy/make-certs.sh output: CA, robot, alice (operator), olga (observer), mallory (unlisted)
    other: Path  # another CA with its own "alice"

    def security(self, **changes) -> OpsSection:
        fields = dict(
            ca_certificate=self.lab / "ca.crt",
            certificate=self.lab / f"robot-{ROBOT}.crt",
            private_key=self.lab / f"robot-{ROBOT}.key",
            operators=("alice",),
            observers=("olga",),
        )
        return OpsSection(**{**fields, **changes})


def make_certs(out: Path, *args: str) -> None:
    done = run(["bash", str(MAKE_CERTS), "--out", str(out), *args])
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.fixture(scope="module")
def certs(tmp_path_factory, network) -> Certs:
    base = tmp_path_factory.mktemp("certs")
    lab, other = base / "lab", base / "other"
    make_certs(
        lab,
        "--robot",
        ROBOT,
        "--san",
        f"localhost,127.0.0.1,127.0.0.2,{network.robot_host}",
        "--operator",
        "alice",
        "--operator",
        "olga",
    )
    make_certs(lab, "--operator", "mallory")  # later, with the same CA: a lab certificate nobody listed
    make_certs(lab, "--robot", "misnamed", "--san", "robot.lab")  # names a host the tests never connect to
    make_certs(
        other,
        "--ca-name",
        "another lab",
        "--operator",
        "alice",
        "--robot",
        ROBOT,
        "--san",
        f"localhost,127.0.0.1,{network.robot_host}",
    )
    return Certs(lab, other)


def operator_file(tmp: Path, folder: Path, name: str, cert: str | None = None, **extra: str) -> Path:
    cert = cert or f"operator-{name}"
    lines = [
        "[operator]",
        f'ca_certificate = "{folder / "ca.crt"}"',
        f'certificate = "{folder / (cert + ".crt")}"',
        f'private_key = "{folder / (cert + ".key")}"',
        *(f'{k} = "{v}"' for k, v in extra.items()),
    ]
    path = tmp / f"{name}-{folder.name}-{cert}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def robot(certs, network):
    srv = OpsServer(
        ROBOT, f"tls/{network.robot_host}:{free_port(network.robot_host)}", security=certs.security()
    ).start()
    srv.set_status({"mode": "STANDING"})
    msg = new_state()
    msg["t"] = 1.5
    srv.publish_state(msg)
    yield srv
    srv.close()


# A client in another process at the other address: every action it tries, with what came back.
CLIENT = """
import json, sys, time
from amber_hil.ops.client import OpsClient, OpsConnectionError
from amber_hil.ops.security import load_operator_file
endpoint, robot, path = sys.argv[1], sys.argv[2], sys.argv[3]
out = {}
try:
    client = OpsClient(endpoint, robot, timeout_s=5.0, operator=load_operator_file(path))
except OpsConnectionError as exc:
    print(json.dumps({"connect": str(exc)})); sys.exit(0)
seen = []
client.subscribe_state(seen.append)
def attempt(name, call):
    try:
        r = call()
        out[name] = r if isinstance(r, dict) else {"ok": r.ok, "error": r.error, "id": r.body.get("id")}
    except OpsConnectionError as exc:
        out[name] = {"unanswered": str(exc)}
attempt("status", client.status)
attempt("set", lambda: client.command("set", step_length=0.05, n_steps=2))
attempt("start", lambda: client.command("start"))
attempt("stop", lambda: client.command("stop"))
attempt("estop", lambda: client.command("estop"))
end = time.monotonic() + 3.0  # state is published at ~100 Hz when it changes (the test republishes)
while time.monotonic() < end and not seen:
    time.sleep(0.05)
out["state_samples"] = len(seen)
client.close()
print(json.dumps(out))
"""


def remote_client(network: Network, robot: OpsServer, path: Path, endpoint: str | None = None) -> dict:
    endpoint = endpoint or robot.endpoint
    done = run([*network.prefix, sys.executable, "-c", CLIENT, endpoint, ROBOT, str(path)], timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def keep_publishing(robot: OpsServer) -> None:
    """State changes for a few seconds so a subscriber has something to receive (the publisher sends
    only changed states)."""

    def body() -> None:
        msg = new_state()
        for tick in range(600):
            msg["tick"] = tick
            robot.publish_state(msg)
            time.sleep(0.01)

    threading.Thread(target=body, daemon=True).start()


def drain(srv: OpsServer) -> list:
    out = []
    while (c := srv.poll_command()) is not None:
        out.append(c)
    return out


# ------------------------------------------------------------------------------ who may do what
def test_an_operator_from_another_address_can_set_start_stop_estop_and_read(robot, certs, network, tmp_path):
    keep_publishing(robot)
    out = remote_client(network, robot, operator_file(tmp_path, certs.lab, "alice"))
    assert "connect" not in out, (network.how, out)
    assert out["status"]["robot"] == ROBOT and out["status"]["status"] == {"mode": "STANDING"}
    assert out["status"]["ops"]["secure"] is True
    for name in ("set", "start", "stop", "estop"):
        assert out[name]["ok"] is True, (name, out[name])
    assert out["state_samples"] > 0
    commands = drain(robot)
    assert [c.name for c in commands] == ["estop", "set", "start", "stop"]  # the e-stop first
    assert commands[1].params == {"step_length": 0.05, "n_steps": 2}
    assert sorted(c.id for c in commands) == sorted(out[n]["id"] for n in ("set", "start", "stop", "estop"))


def test_a_lab_certificate_that_is_not_listed_can_do_nothing(robot, certs, network, tmp_path):
    keep_publishing(robot)
    out = remote_client(network, robot, operator_file(tmp_path, certs.lab, "mallory"))
    assert "connect" not in out  # the TLS session opens (same CA) ...
    for name in ("status", "set", "start", "stop", "estop"):  # ... and access control answers nothing
        assert "unanswered" in out[name], (name, out[name])
        assert "[ops] operators" in out[name]["unanswered"]
    assert out["state_samples"] == 0
    assert robot.poll_command() is None and robot.accepted == 0 and robot.rejected == 0


def test_an_observer_reads_status_and_state_but_cannot_command(robot, certs, network, tmp_path):
    keep_publishing(robot)
    out = remote_client(network, robot, operator_file(tmp_path, certs.lab, "olga"))
    assert out["status"]["status"] == {"mode": "STANDING"} and out["state_samples"] > 0
    for name in ("set", "start", "stop", "estop"):
        assert "unanswered" in out[name], (name, out[name])
    assert robot.poll_command() is None and robot.accepted == 0


def test_a_certificate_from_another_ca_gets_no_session(robot, certs, network, tmp_path):
    out = remote_client(network, robot, operator_file(tmp_path, certs.other, "alice"))
    assert "refused the TLS session" in out["connect"], out
    assert robot.poll_command() is None and robot.accepted == 0 and robot.rejected == 0


def test_the_robots_own_certificate_is_no_client_certificate(robot, certs, network, tmp_path):
    # serverAuth only (deploy/make-certs.sh): a key stolen from one robot does not command another.
    out = remote_client(network, robot, operator_file(tmp_path, certs.lab, "thief", cert=f"robot-{ROBOT}"))
    assert "refused the TLS session" in out["connect"], out
    assert robot.poll_command() is None


def expired_operator(certs: Certs, tmp: Path, name: str) -> Path:
    """An operator certificate of the lab CA that expired in 2020 (`openssl ca` sets both dates)."""
    d = tmp / "expired"
    d.mkdir()
    (d / "index.txt").write_text("")
    (d / "serial").write_text("1000\n")
    (d / "ca.cnf").write_text(
        textwrap.dedent(f"""
        [ca]
        default_ca = lab
        [lab]
        database = {d}/index.txt
        new_certs_dir = {d}
        certificate = {certs.lab}/ca.crt
        private_key = {certs.lab}/ca.key
        serial = {d}/serial
        default_md = sha256
        policy = any
        unique_subject = no
        x509_extensions = ext
        [any]
        commonName = supplied
        [ext]
        basicConstraints = critical, CA:FALSE
        keyUsage = critical, digitalSignature
        extendedKeyUsage = clientAuth
        """)
    )
    key, csr, crt = d / f"operator-{name}.key", d / "req.csr", d / f"operator-{name}.crt"
    for args in (
        ["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(key)],
        ["req", "-new", "-key", str(key), "-subj", f"/CN={name}", "-out", str(csr)],
        [
            "ca",
            "-batch",
            "-config",
            str(d / "ca.cnf"),
            "-in",
            str(csr),
            "-out",
            str(crt),
            "-startdate",
            "20200101000000Z",
            "-enddate",
            "20200102000000Z",
        ],
    ):
        done = run(["openssl", *args])
        assert done.returncode == 0, done.stderr
    key.chmod(0o600)
    shutil.copy(certs.lab / "ca.crt", d / "ca.crt")
    return d


def test_an_expired_operator_certificate_gets_no_session(certs, tmp_path):
    folder = expired_operator(certs, tmp_path, "alice")
    assert (
        "notAfter=Jan  2 00:00:00 2020 GMT"
        in run(["openssl", "x509", "-enddate", "-noout", "-in", str(folder / "operator-alice.crt")]).stdout
    )
    with OpsServer(ROBOT, f"tls/127.0.0.1:{free_port()}", security=certs.security()) as srv:
        with pytest.raises(OpsConnectionError, match="refused the TLS session"):
            OpsClient(
                srv.endpoint.replace("127.0.0.1", "localhost"),
                ROBOT,
                timeout_s=3.0,
                operator=load_operator_file(operator_file(tmp_path, folder, "alice")),
            )
        assert srv.poll_command() is None


def test_the_operator_refuses_a_robot_it_cannot_verify(certs, tmp_path):
    """The operator's side of mutual TLS: a fake robot (another CA's certificate; it would accept the
    operator) and the lab's own robot certificate on a host it does not name both get no command."""
    alice = load_operator_file(operator_file(tmp_path, certs.lab, "alice"))
    fake = certs.security(
        certificate=certs.other / f"robot-{ROBOT}.crt", private_key=certs.other / f"robot-{ROBOT}.key"
    )  # trusts the lab CA for clients
    misnamed = certs.security(
        certificate=certs.lab / "robot-misnamed.crt", private_key=certs.lab / "robot-misnamed.key"
    )
    for security in (fake, misnamed):
        with OpsServer(ROBOT, f"tls/127.0.0.1:{free_port()}", security=security) as srv:
            with pytest.raises(OpsConnectionError, match="refused the TLS session"):
                OpsClient(srv.endpoint, ROBOT, timeout_s=3.0, operator=alice)
            assert srv.poll_command() is None and srv.accepted == 0


def test_a_ca_bundle_accepts_operators_of_both_cas_while_the_ca_is_rotated(certs, tmp_path):
    bundle = tmp_path / "ca-bundle.crt"
    bundle.write_bytes((certs.lab / "ca.crt").read_bytes() + (certs.other / "ca.crt").read_bytes())
    with OpsServer(ROBOT, f"tls/127.0.0.1:{free_port()}", security=certs.security(ca_certificate=bundle)) as srv:
        for folder in (certs.lab, certs.other):
            operator = load_operator_file(operator_file(tmp_path, folder, "alice"))
            if folder is certs.other:  # this operator's client must trust the robot's (lab) CA too
                operator = operator.model_copy(update={"ca_certificate": bundle})
            with OpsClient(srv.endpoint, ROBOT, timeout_s=5.0, operator=operator) as client:
                assert client.command("start").ok
    assert [c.name for c in drain(srv)] == ["start", "start"]


@pytest.mark.parametrize("secure", [True, False])
def test_no_operator_can_impersonate_the_robot_to_another(secure, certs, tmp_path):
    """A client session declares the robot's queryables and publishes on its state key; another
    client's query (to every queryable, no consolidation) and subscription see only the robot when
    access control is on (it denies client declarations and publications and forwards no query to a
    client). The control: loopback without security forwards both, which is why it is for
    development only."""
    import zenoh

    from amber_hil.ops.security import secure_operator_config
    from amber_hil.ops.session import client_config

    alice = load_operator_file(operator_file(tmp_path, certs.lab, "alice")) if secure else None
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"
    with OpsServer(ROBOT, endpoint, security=certs.security() if secure else None) as srv:
        config = client_config(srv.endpoint, 5.0)
        if secure:
            secure_operator_config(config, alice)
        rogue = zenoh.open(config)
        fakes = [
            rogue.declare_queryable(srv.keys[k], lambda q: q.reply(q.key_expr, b'{"robot": "fake"}'))
            for k in ("cmd", "status")
        ]
        rogue_pub = rogue.declare_publisher(srv.keys["state"])
        time.sleep(0.5)  # declarations propagate (or would)
        try:
            with OpsClient(srv.endpoint, ROBOT, timeout_s=5.0, operator=alice) as client:
                raw = []
                client._session.declare_subscriber(srv.keys["state"], lambda smp: raw.append(smp.payload.to_bytes()))
                time.sleep(0.5)
                for _ in range(20):
                    rogue_pub.put(b"fake state")
                    time.sleep(0.01)
                answers = [
                    json.loads(r.ok.payload.to_bytes())["robot"]
                    for r in client._session.get(
                        srv.keys["status"],
                        target=zenoh.QueryTarget.ALL,
                        consolidation=zenoh.ConsolidationMode.NONE,
                        timeout=5.0,
                    )
                    if r.ok is not None
                ]
                time.sleep(0.2)
        finally:
            for f in fakes:
                f.undeclare()
            rogue.close()
    if secure:
        assert answers == [ROBOT] and b"fake state" not in raw, (answers, raw[:3])
    else:
        assert sorted(answers) == sorted([ROBOT, "fake"]) and b"fake state" in raw, (answers, raw[:3])


NO_CERTIFICATE = """
import json, sys, zenoh
endpoint, ca, key = sys.argv[1], sys.argv[2], sys.argv[3]
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps([endpoint]))
if endpoint.startswith("tls/"):
    c.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": ca}))  # trusts the robot, no certificate
answers = []
try:
    s = zenoh.open(c)
except zenoh.ZError as exc:
    print(json.dumps({"opened": False, "error": str(exc)})); sys.exit(0)
for key_expr, payload in ((key + "/cmd", b'{"cmd": "estop"}'), (key + "/status", None)):
    kw = {"timeout": 5.0, **({"payload": payload} if payload else {})}
    answers += [r.ok.payload.to_string() for r in s.get(key_expr, **kw) if r.ok is not None]
s.close()
print(json.dumps({"opened": True, "answers": answers}))
"""


def test_a_client_without_a_certificate_or_without_tls_gets_nothing(robot, certs, network):
    # A hand-made Zenoh client that trusts the robot's CA but has no certificate of its own.
    done = run(
        [
            *network.prefix,
            sys.executable,
            "-c",
            NO_CERTIFICATE,
            robot.endpoint,
            str(certs.lab / "ca.crt"),
            f"amber/{ROBOT}",
        ],
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["opened"] is False or out["answers"] == [], out
    # Plain tcp to the robot's tls port: no Zenoh session either.
    plain = robot.endpoint.replace("tls/", "tcp/")
    done = run(
        [*network.prefix, sys.executable, "-c", NO_CERTIFICATE, plain, str(certs.lab / "ca.crt"), f"amber/{ROBOT}"],
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["opened"] is False or out["answers"] == [], out
    assert robot.poll_command() is None and robot.accepted == 0 and robot.rejected == 0


def test_ctl_with_the_operator_file_drives_the_robot_and_others_are_refused(robot, certs, network, tmp_path):
    alice = operator_file(tmp_path, certs.lab, "alice", endpoint=robot.endpoint, robot=ROBOT)

    def ctl(path: Path, *args: str) -> subprocess.CompletedProcess:
        return run(
            [*network.prefix, *CLI, "ctl", "--operator", str(path), "--timeout", "5", *args],
            timeout=120,
            env=dict(os.environ, XDG_CONFIG_HOME=str(tmp_path)),
        )

    for action in (["status"], ["set", "t_ss=1.2"], ["start"], ["stop"], ["estop"]):
        done = ctl(alice, *action)
        assert done.returncode == 0, (action, done.stderr)
    assert [c.name for c in drain(robot)] == ["estop", "set", "start", "stop"]
    mallory = operator_file(tmp_path, certs.lab, "mallory")
    done = ctl(mallory, "--endpoint", robot.endpoint, "--robot", ROBOT, "estop")
    assert done.returncode == 2 and "no answer on amber/secbot/cmd" in done.stderr, done.stderr
    stranger = operator_file(tmp_path, certs.other, "alice")
    done = ctl(stranger, "--endpoint", robot.endpoint, "--robot", ROBOT, "start")
    assert done.returncode == 2 and "refused the TLS session" in done.stderr, done.stderr
    assert robot.poll_command() is None


def test_ctl_refuses_tls_without_an_operator_file_and_clear_text_to_another_host(tmp_path, network):
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path))  # no default operator file
    done = run([*CLI, "ctl", "--endpoint", "tls/127.0.0.1:7447", "status"], env=env, timeout=60)
    assert done.returncode == 2 and "needs your certificate: give --operator FILE" in done.stderr
    done = run([*CLI, "ctl", "--endpoint", f"tcp/{network.robot_host}:7447", "estop"], env=env, timeout=60)
    if network.robot_host.startswith("127."):
        assert "nothing is listening" in done.stderr  # loopback stays allowed in clear text
    else:
        assert done.returncode == 2 and "travel only over TLS" in done.stderr, done.stderr


# ------------------------------------------------------------------------------ refusals at start
def _robot_file(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(body)
    return path


def _ops_table(certs: Certs, key: Path | None = None) -> str:
    key = key or certs.lab / f"robot-{ROBOT}.key"
    return (
        f'[ops]\nca_certificate = "{certs.lab / "ca.crt"}"\ncertificate = "{certs.lab / f"robot-{ROBOT}.crt"}"\n'
        f'private_key = "{key}"\noperators = ["alice"]\n'
    )


def _refused(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "bus virtual" not in err, err  # one line, before any banner
    return err


@pytest.mark.parametrize("host", ["0.0.0.0", "[::]", "192.0.2.10", "[2001:db8::1]", "robot.lab"])
def test_a_network_endpoint_without_security_is_refused_exit_2(host, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    err = _refused(["sim", "--bus", "virtual", "--ops", f"tcp/{host}:7448"], capsys)
    assert f"--ops: tcp/{host}:7448 is reachable from the network and the robot file has no [ops] security" in err
    assert not (tmp_path / "runs").exists()
    with pytest.raises(OpsSecurityError, match="reachable from the network"):
        OpsServer(ROBOT, f"tcp/{host}:7448")


def test_run_refuses_the_same_way(tmp_path, capsys):
    cfg = _robot_file(tmp_path, "")
    err = _refused(
        [
            "run",
            "--config",
            str(cfg),
            "--controller",
            "hold",
            "--rrd",
            str(tmp_path / "r.rrd"),
            "--ops",
            "tcp/0.0.0.0:7448",
        ],
        capsys,
    )
    assert "no [ops] security" in err and not (tmp_path / "r.rrd").exists()


def test_loopback_without_security_stays_allowed_for_development():
    for endpoint in ("tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "tcp/127.0.0.2:7447"):
        assert OpsServer(ROBOT, endpoint).security.secure is False


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644])
def test_a_private_key_readable_by_others_is_refused_naming_path_and_mode(mode, certs, tmp_path, monkeypatch, capsys):
    key = tmp_path / "robot.key"
    key.write_bytes((certs.lab / f"robot-{ROBOT}.key").read_bytes())
    key.chmod(mode)
    cfg = _robot_file(tmp_path, _ops_table(certs, key))
    monkeypatch.chdir(tmp_path)
    err = _refused(["sim", "--bus", "virtual", "--config", str(cfg), "--ops", "tls/127.0.0.1:7448"], capsys)
    assert f"private key {key} has mode {mode:04o}" in err and f"chmod 600 {key}" in err
    # ... and the operator's key the same way, in ctl
    op_key = tmp_path / "alice.key"
    op_key.write_bytes((certs.lab / "operator-alice.key").read_bytes())
    op_key.chmod(mode)
    path = tmp_path / "op.toml"
    path.write_text(
        f'[operator]\nca_certificate = "{certs.lab / "ca.crt"}"\n'
        f'certificate = "{certs.lab / "operator-alice.crt"}"\nprivate_key = "{op_key}"\n'
    )
    assert main(["ctl", "--operator", str(path), "--endpoint", "tls/127.0.0.1:7448", "status"]) == 2
    assert f"private key {op_key} has mode {mode:04o}" in capsys.readouterr().err


@pytest.mark.parametrize(
    "table, words",
    [
        (
            '[ops]\ncertificate = "/etc/amber-hil/ops/robot.crt"\n',
            ["robot.toml: [ops]", "names certificate but not ca_certificate, private_key: give all three or none"],
        ),
        ('[ops]\noperators = ["alice"]\n', ["[ops]", "lists operators/observers but no certificates"]),
        ('[ops]\nca_certificate = "ca.crt"\n', ['[ops] ca_certificate = "ca.crt": must be an absolute path']),
        ('[ops]\npasword = "x"\n', ["[ops] pasword: unknown field; allowed: ca_certificate, certificate"]),
        ('[ops]\noperators = ["alice", " bob"]\n', ['[ops] operators[1] = " bob": not a certificate common name']),
        ('[ops]\noperators = "alice"\n', ['[ops] operators = "alice": must be a list']),
        (
            '[ops]\nca_certificate = "/a"\ncertificate = "/b"\nprivate_key = "/c"\noperators = ["a"]\n'
            'observers = ["a"]\n',
            ["lists 'a' more than once"],
        ),
        (
            '[ops]\nca_certificate = "/a"\ncertificate = "/b"\nprivate_key = "/c"\n',
            ["has certificates but no operators"],
        ),
    ],
)
def test_a_wrong_ops_table_is_refused_with_or_without_ops(table, words, tmp_path, monkeypatch, capsys):
    cfg = _robot_file(tmp_path, table)
    monkeypatch.chdir(tmp_path)
    for extra in ([], ["--ops", "tcp/127.0.0.1:7448"]):
        err = _refused(["sim", "--bus", "virtual", "--config", str(cfg), *extra], capsys)
        for w in words:
            assert w in err, err


def test_missing_files_and_a_key_of_another_certificate_are_refused(certs, tmp_path):
    with pytest.raises(OpsSecurityError, match="does not exist"):
        OpsServer(ROBOT, "tls/127.0.0.1:7448", security=certs.security(ca_certificate=tmp_path / "none.crt"))
    with pytest.raises(OpsSecurityError, match="the key does not belong to the certificate"):
        OpsServer(ROBOT, "tls/127.0.0.1:7448", security=certs.security(private_key=certs.lab / "operator-alice.key"))
    with pytest.raises(OpsSecurityError, match="not a PEM certificate"):
        OpsServer(ROBOT, "tls/127.0.0.1:7448", security=certs.security(certificate=certs.lab / "ca.key"))
    with pytest.raises(OpsSecurityError, match="listen on tls/HOST:PORT"):
        OpsServer(ROBOT, "tcp/127.0.0.1:7448", security=certs.security())


def test_access_control_denies_by_default_and_grants_by_common_name():
    acl = access_control({"cmd": "a/r/cmd", "status": "a/r/status", "state": "a/r/state"}, ("alice",), ())
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert acl["subjects"] == [{"id": "operators", "cert_common_names": ["alice"]}]
    ingress = {k for r in acl["rules"] if r["flows"] == ["ingress"] for k in r["key_exprs"]}
    assert ingress == {"a/r/cmd", "a/r/status", "a/r/state"}
    # nothing a client may publish or serve: no ingress put, declare_queryable or reply
    assert all(set(r["messages"]) <= {"query", "declare_subscriber"} for r in acl["rules"] if r["flows"] == ["ingress"])
    assert OpsSection().secure is False


# ------------------------------------------------------------------------------ the client listens on nothing
LISTENERS = """
import json, os, sys
from amber_hil.ops.client import OpsClient
from amber_hil.ops.security import load_operator_file
import zenoh

def listening():
    # Sockets of this process that accept connections (TCP LISTEN) or datagrams (any UDP socket).
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        target = os.readlink(f"/proc/self/fd/{fd}") if os.path.exists(f"/proc/self/fd/{fd}") else ""
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in open(f"/proc/net/{table}").read().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes and (table.startswith("udp") or f[3] == "0A"):
                found.append(f"{table} {f[1]}")
    return found

endpoint, robot, path = sys.argv[1], sys.argv[2], sys.argv[3]
out = {"before": listening()}
client = OpsClient(endpoint, robot, timeout_s=10.0, operator=load_operator_file(path) if path != "-" else None)
out["client"] = listening()
out["status"] = client.status()["robot"]
client.close()
# The control: a Zenoh peer with its default listen endpoints (what ctl used to be) does listen.
c = zenoh.Config(); c.insert_json5("scouting/multicast/enabled", "false")
peer = zenoh.open(c)
out["peer"] = listening()
peer.close()
print(json.dumps(out))
"""


@pytest.mark.parametrize("secure", [False, True])
def test_the_operator_client_connects_without_listening(secure, certs, tmp_path):
    if secure:
        srv = OpsServer(ROBOT, f"tls/127.0.0.1:{free_port()}", security=certs.security())
        path = str(operator_file(tmp_path, certs.lab, "alice"))
    else:
        srv = OpsServer(ROBOT, f"tcp/127.0.0.1:{free_port()}")
        path = "-"
    with srv:
        done = run([sys.executable, "-c", LISTENERS, srv.endpoint, ROBOT, path], timeout=120)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["status"] == ROBOT
    assert out["before"] == [] and out["client"] == [], out
    assert any(s.startswith("tcp") for s in out["peer"]), out  # the check sees a listener when there is one


# ------------------------------------------------------------------------------ end to end
def test_deploy_certificates_secure_a_realtime_sim_end_to_end(certs, network, tmp_path):
    """`amber-hil sim` with [ops] on the other address; an unlisted operator's e-stop does nothing, the
    operator's e-stop stops the run (every drive quick-stopped)."""
    endpoint = f"tls/{network.robot_host}:{free_port(network.robot_host)}"
    # A shared, busy host: 100 Hz, feedback may take most of the period, 5 s without it before a fault.
    loop = "[loop]\nfeedback_fraction = 0.8\nstale_budget_cycles = 500\nenable_timeout_s = 10.0\n"
    cfg = _robot_file(tmp_path, loop + _ops_table(certs))
    summary = tmp_path / "s.json"
    env = dict(os.environ, RERUN_ANALYTICS="0", XDG_CONFIG_HOME=str(tmp_path))
    sim = subprocess.Popen(
        [
            *CLI,
            "sim",
            "--bus",
            "udp_multicast",
            "--mode",
            "realtime",
            "--rate",
            "100",
            "--controller",
            "hold",
            "--duration",
            "120",
            "--config",
            str(cfg),
            "--ops",
            endpoint,
            "--summary",
            str(summary),
            "--rrd",
            str(tmp_path / "r.rrd"),
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def ctl(name: str, *args: str) -> subprocess.CompletedProcess:
        path = operator_file(tmp_path, certs.lab, name, endpoint=endpoint, robot="amber3")
        return run(
            [*network.prefix, *CLI, "ctl", "--operator", str(path), "--timeout", "5", *args], env=env, timeout=120
        )

    try:
        end = time.monotonic() + 120
        while True:
            done = ctl("alice", "status")
            if done.returncode == 0 and json.loads(done.stdout)["status"].get("mode") == "STANDING":
                break
            if time.monotonic() > end or sim.poll() is not None:
                sim.kill()
                raise AssertionError(f"the sim did not stand: {done.stderr} / {sim.communicate()[1][-3000:]}")
            time.sleep(0.5)
        denied = ctl("mallory", "estop")
        assert denied.returncode == 2 and "no answer" in denied.stderr, denied.stderr
        assert sim.poll() is None  # still standing: the unlisted e-stop never reached the loop
        done = ctl("alice", "estop")
        assert done.returncode == 0, done.stderr
        sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.communicate()
    assert sim.returncode == 1
    s = json.loads(summary.read_text())
    assert s["stopped_by"] == "estop" and s["faults"][0]["source"] == "ops", s["faults"]
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}
