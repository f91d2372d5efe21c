"""The hard-period HIL loop (docs/design.md §6): clock, real-time set-up, modes, timing, the tick, summary."""
