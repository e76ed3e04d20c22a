"""ctm: computed-torque control without velocity sensors, over Eclipse Zenoh."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ctm")  # one source: the package's metadata, as the log's provenance reads it
except PackageNotFoundError:  # a checkout on sys.path that was never installed
    __version__ = "0+unknown"
