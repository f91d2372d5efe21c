"""The typed schema of the robot file and the plant file: pydantic models, one per table.

A leaf like `amber_hil.robot`: it imports nothing else of the project, so every layer may read its own
section's type from here. Files are read and merged by `amber_hil.config`; after loading, code reads
these frozen models, never the raw TOML dict.
"""
