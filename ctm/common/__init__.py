"""The computing core of ctm: models, control laws, observers, plant simulation, metrics. No I/O."""
