"""Operator channel over Zenoh: state publisher, command queryable, status queryable (docs/ops.md)."""
