"""The operator channel's security: the robot file's [ops] table and the operator file's [operator] table.

Both name files, never hold secrets: a lab CA certificate, a certificate and its private key (PEM, made
by deploy/make-certs.sh). The robot's table also says which certificate common names may command
(`operators`) and which may only read status and state (`observers`). Paths are absolute (`~` is
expanded): the robot's service runs in its own working directory, so a relative path would depend on
where it was started. Whether the files exist and are private is checked when ops starts
(amber_hil.ops.security), not when the file is read: a robot file is valid on a machine without keys.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, Field, model_validator

from amber_hil.schema.section import Section


def _absolute(path: Path) -> Path:
    path = path.expanduser()
    if not path.is_absolute():
        raise ValueError("must be an absolute path, e.g. /etc/amber-hil/ops/ca.crt")
    return path


def _common_name(name: str) -> str:
    if not name or name != name.strip() or not name.isprintable() or len(name) > 64:
        raise ValueError("not a certificate common name: 1..64 printable characters, no outer spaces")
    return name


# TOML gives a path as a string: strict mode would want a Path object.
PemFile = Annotated[Path, Field(strict=False), AfterValidator(_absolute)]
CommonName = Annotated[str, AfterValidator(_common_name)]


class OpsSection(Section):
    """[ops] of the robot file. Empty: no security, which ops accepts on a loopback endpoint only."""

    ca_certificate: PemFile | None = None
    """The lab CA's certificate: operator certificates must be signed by it (several CAs may be
    concatenated in this file while a CA is rotated)."""
    certificate: PemFile | None = None
    """The robot's own certificate (its subjectAltNames are the names operators connect to)."""
    private_key: PemFile | None = None
    """The robot certificate's private key: readable by the robot's user only (mode 0600 or 0400)."""
    operators: tuple[CommonName, ...] = ()
    """Common names of operator certificates allowed to command (start, stop, set, estop) and read."""
    observers: tuple[CommonName, ...] = ()
    """Common names allowed to read status and state only."""

    @model_validator(mode="after")
    def _complete(self) -> OpsSection:
        files = {
            "ca_certificate": self.ca_certificate,
            "certificate": self.certificate,
            "private_key": self.private_key,
        }
        given = [k for k, v in files.items() if v is not None]
        if given and len(given) < 3:
            missing = [k for k in files if k not in given]
            raise ValueError(f"names {', '.join(given)} but not {', '.join(missing)}: give all three or none")
        if not given and (self.operators or self.observers):
            raise ValueError(
                "lists operators/observers but no certificates: give ca_certificate, certificate "
                "and private_key (deploy/make-certs.sh makes them)"
            )
        if given and not self.operators:
            raise ValueError(
                "has certificates but no operators: list the common names allowed to command, "
                'e.g. operators = ["alice"]'
            )
        names = [*self.operators, *self.observers]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(
                f"lists {', '.join(map(repr, twice))} more than once (operators may also read; "
                "an operator is never an observer too)"
            )
        return self

    @property
    def secure(self) -> bool:
        return self.ca_certificate is not None


class OperatorSection(Section):
    """[operator] of an operator's file (`amber-hil ctl --operator FILE`): who this operator is."""

    ca_certificate: PemFile
    """The lab CA's certificate: the robot's certificate must be signed by it."""
    certificate: PemFile
    """This operator's certificate; its common name is what the robot's [ops] operators list."""
    private_key: PemFile
    """Its private key: readable by the operator only (mode 0600 or 0400)."""
    endpoint: str | None = None
    """The robot's endpoint when --endpoint is not given, e.g. tls/amber3.lab:7447."""
    robot: str | None = None
    """The robot's name when --robot is not given."""


class OperatorFile(Section):
    """An operator file: one [operator] table."""

    operator: OperatorSection
