"""The recorder: everything a run publishes into one MCAP, `ctm serve recorder`."""
