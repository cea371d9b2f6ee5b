"""Real-time control of robots (xArm, the simulator) under language, with recording (docs/runner.md)."""
