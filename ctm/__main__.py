"""`python -m ctm …`: the `ctm` executable, where its script is not on the PATH. A service that the
launcher forks does not run this again (multiprocessing skips a `__main__` module), as it would
`python -m ctm.cli`."""

from ctm.entry import main

main()
