"""Operator channel over Zenoh: state publisher, command and status queryables, mutual TLS and access
control (docs/ops.md)."""
