"""What every service runs on: the Zenoh node and its config, the MCAP log, the clock, scheduling, signals, run keys, the viewers' topics."""
