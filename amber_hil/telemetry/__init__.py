"""Telemetry: per-tick snapshots into a preallocated ring, drained to Rerun by a telemetry thread.

See docs/telemetry.md for the snapshot fields and every entity path.
"""
