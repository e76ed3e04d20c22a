"""The event-driven controller: one Torque and one Telemetry per State, `ctm serve controller`."""
