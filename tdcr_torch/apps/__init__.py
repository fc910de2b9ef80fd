"""User-facing applications: plots/reports (and, later, the teleoperation recorder)."""
