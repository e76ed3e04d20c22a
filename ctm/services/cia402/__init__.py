"""The CANopen CiA 402 drive (cyclic synchronous torque over python-can) and emulated servos to test it against."""
