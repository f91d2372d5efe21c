"""Ops security: mutual TLS with a lab CA, and Zenoh access control by certificate common name.

The robot listens on `tls/HOST:PORT` with its own certificate and asks every client for one signed
by the lab CA: without one, or with one from another CA, the TLS handshake fails and no Zenoh
session exists. On the sessions that do exist, Zenoh's access control (deny by default) lets the
common names in [ops] `operators` query `amber/<robot>/cmd` and `/status` and subscribe to `/state`,
and those in `observers` only the last two. The files are checked before Zenoh sees them: present,
PEM, the key matches its certificate, and a private key readable by its owner only. The threat model
and certificate rotation are in docs/ops.md "Security".
"""

from __future__ import annotations

import json
import os
import ssl
import stat
import tomllib
from collections.abc import Mapping
from pathlib import Path

import pydantic
import zenoh

from amber_hil.ops.session import OpsConfigError, is_loopback
from amber_hil.schema.errors import format_errors
from amber_hil.schema.ops import OperatorFile, OperatorSection, OpsSection

SECURE_PROTOCOL = "tls"


class OpsSecurityError(OpsConfigError):
    """Security is missing where it is needed, or a credential file is absent, malformed or not private."""


# ------------------------------------------------------------------------------ the operator file
def load_operator_file(path: Path | str) -> OperatorSection:
    """An operator file (`[operator]` table), its credential files checked. Errors in the robot
    file's format (docs/config.md), all of them on one line."""
    path = Path(path).expanduser()
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise OpsSecurityError(f"operator file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise OpsSecurityError(f"operator file {path} is not valid TOML: {exc}") from None
    try:
        section = OperatorFile.model_validate(doc).operator
    except pydantic.ValidationError as exc:
        lines = format_errors(exc, doc, OperatorFile.model_json_schema(), lambda loc: f"operator file {path}")
        raise OpsSecurityError("; ".join(lines)) from None
    check_credentials(section.ca_certificate, section.certificate, section.private_key)
    return section


# ------------------------------------------------------------------------------ the files
def check_private_file(path: Path, what: str) -> None:
    """A private key: a regular file only its owner may read or write."""
    check_readable(path, what)
    mode = stat.S_IMODE(os.stat(path).st_mode)
    if mode & 0o077:
        raise OpsSecurityError(
            f"{what} {path} has mode {mode:04o}: a private key must not be readable or writable by group or "
            f"others; chmod 600 {path}"
        )


def check_readable(path: Path, what: str) -> None:
    if not path.exists():
        raise OpsSecurityError(f"{what} {path} does not exist (deploy/make-certs.sh makes it)")
    if not path.is_file():
        raise OpsSecurityError(f"{what} {path} is not a regular file")
    if not os.access(path, os.R_OK):
        raise OpsSecurityError(f"{what} {path} is not readable by this user (uid {os.geteuid()})")


def check_credentials(ca_certificate: Path, certificate: Path, private_key: Path) -> None:
    """The three files exist, the key is private, each parses, and the key belongs to the certificate."""
    check_readable(ca_certificate, "CA certificate")
    check_readable(certificate, "certificate")
    check_private_file(private_key, "private key")
    for path, what in ((ca_certificate, "CA certificate"), (certificate, "certificate")):
        if b"-----BEGIN CERTIFICATE-----" not in path.read_bytes():
            raise OpsSecurityError(f"{what} {path} is not a PEM certificate (no BEGIN CERTIFICATE block)")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        context.load_verify_locations(cafile=str(ca_certificate))
    except ssl.SSLError as exc:
        raise OpsSecurityError(f"CA certificate {ca_certificate} cannot be read: {exc.reason or exc}") from None
    try:
        context.load_cert_chain(str(certificate), str(private_key))
    except ssl.SSLError as exc:
        reason = "the key does not belong to the certificate" if "KEY_VALUES_MISMATCH" in str(exc) else str(exc)
        raise OpsSecurityError(f"certificate {certificate} with private key {private_key}: {reason}") from None


# ------------------------------------------------------------------------------ the robot side
def check_listen(endpoint: str, security: OpsSection) -> None:
    """The rule: TLS when security is configured; no security only on a loopback endpoint."""
    proto = endpoint.split("/", 1)[0]
    if security.secure:
        if proto != SECURE_PROTOCOL:
            raise OpsSecurityError(
                f"{endpoint}: the robot file's [ops] configures TLS, so listen on tls/HOST:PORT (not {proto}/)"
            )
        return
    if proto == SECURE_PROTOCOL:
        raise OpsSecurityError(
            f"{endpoint}: a tls/ endpoint needs the robot file's [ops] ca_certificate, certificate, private_key "
            'and operators (deploy/make-certs.sh; docs/ops.md "Security")'
        )
    if not is_loopback(endpoint):
        raise OpsSecurityError(
            f"{endpoint} is reachable from the network and the robot file has no [ops] security: anyone there "
            'could drive the robot; configure [ops] and listen on tls/HOST:PORT (docs/ops.md "Security"), '
            "or use a loopback endpoint such as tcp/127.0.0.1:7447"
        )


def ops_security_for(endpoint: str, security: OpsSection) -> OpsSection:
    """The robot file's [ops] (validated with the file, amber_hil.schema.RobotFile), fit to listen on
    `endpoint`: the listen rule and, when configured, the credential files checked (OpsSecurityError)."""
    check_listen(endpoint, security)
    if security.secure:
        check_credentials(security.ca_certificate, security.certificate, security.private_key)
    return security


def access_control(keys: Mapping[str, str], operators: tuple[str, ...], observers: tuple[str, ...]) -> dict:
    """Zenoh `access_control` for one robot: deny by default; operators command and read, observers read.

    Ingress is what a client sends (its queries, its subscriptions); egress is what the robot sends
    back (replies, state samples, the declarations that let a client find them). Nothing is allowed
    that the robot does not serve: a client cannot declare a queryable or publish (impersonate the
    robot to another operator), and the robot forwards nobody's queries."""
    rules = [
        {
            "id": "command",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [keys["cmd"]],
        },
        {
            "id": "read",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query", "declare_subscriber"],
            "key_exprs": [keys["status"], keys["state"]],
        },
        {
            "id": "answer commands",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["reply", "declare_queryable"],
            "key_exprs": [keys["cmd"]],
        },
        {
            "id": "answer reads",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["reply", "declare_queryable", "put"],
            "key_exprs": [keys["status"], keys["state"]],
        },
    ]
    subjects = [{"id": "operators", "cert_common_names": list(operators)}]
    policies = [
        {"id": "operators", "rules": ["command", "read", "answer commands", "answer reads"], "subjects": ["operators"]}
    ]
    if observers:
        subjects.append({"id": "observers", "cert_common_names": list(observers)})
        policies.append({"id": "observers", "rules": ["read", "answer reads"], "subjects": ["observers"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def secure_robot_config(config: zenoh.Config, security: OpsSection, keys: Mapping[str, str]) -> None:
    """Add mutual TLS and access control to the robot's session config (security.secure)."""
    config.insert_json5("transport/link/protocols", json.dumps([SECURE_PROTOCOL]))
    config.insert_json5(
        "transport/link/tls",
        json.dumps(
            {
                "root_ca_certificate": str(security.ca_certificate),
                "listen_certificate": str(security.certificate),
                "listen_private_key": str(security.private_key),
                "enable_mtls": True,  # a client without a certificate signed by the CA gets no session
                "close_link_on_expiration": True,  # an operator's session ends when their certificate expires
            }
        ),
    )
    config.insert_json5("access_control", json.dumps(access_control(keys, security.operators, security.observers)))


# ------------------------------------------------------------------------------ the operator side
def secure_operator_config(config: zenoh.Config, operator: OperatorSection) -> None:
    """Add the operator's certificate (presented to the robot) and the CA (to check the robot's)."""
    config.insert_json5(
        "transport/link/tls",
        json.dumps(
            {
                "root_ca_certificate": str(operator.ca_certificate),
                "connect_certificate": str(operator.certificate),
                "connect_private_key": str(operator.private_key),
                "enable_mtls": True,  # without it the client does not present its certificate
                "verify_name_on_connect": True,  # the robot's certificate must name the host connected to
            }
        ),
    )


def check_connect(endpoint: str, operator: OperatorSection | None) -> None:
    """An operator's commands travel in TLS to anything but loopback; tls/ needs the operator's files."""
    proto = endpoint.split("/", 1)[0]
    if proto == SECURE_PROTOCOL and operator is None:
        raise OpsSecurityError(
            f"{endpoint}: a tls/ endpoint needs your certificate: give --operator FILE (an [operator] table with "
            'ca_certificate, certificate, private_key; docs/ops.md "Security")'
        )
    if proto != SECURE_PROTOCOL and not is_loopback(endpoint):
        raise OpsSecurityError(
            f"{endpoint}: commands to another host travel only over TLS: use tls/HOST:PORT with --operator FILE"
        )
