"""The process shells of a distributed run: each moves messages between Zenoh and the core in `common/`."""
