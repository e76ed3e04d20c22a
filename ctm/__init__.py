"""ctm: computed-torque control without velocity sensors, over Eclipse Zenoh."""

__version__ = "0.1.0"
