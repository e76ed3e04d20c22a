"""The gateway runtime: the plant process, with any drive behind it (`ctm serve plant`)."""
