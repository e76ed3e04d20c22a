"""ctm: computed-torque control without velocity sensors, over Eclipse Zenoh."""


def __getattr__(name: str) -> str:
    # Looked up when first asked for, not at import: `ctm arm` must act within half a second of being typed.
    if name != "__version__":
        raise AttributeError(f"module 'ctm' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    global __version__
    try:
        __version__ = version("ctm")  # one source: the package's metadata, as the log's provenance reads it
    except PackageNotFoundError:  # a checkout on sys.path that was never installed
        __version__ = "0+unknown"
    return __version__
