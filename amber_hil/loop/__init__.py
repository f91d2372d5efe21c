"""The hard-period HIL loop (DESIGN section 6): clock, real-time set-up, modes, timing, the tick, summary."""
