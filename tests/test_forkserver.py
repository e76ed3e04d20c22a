"""Service processes forked from the forkserver, as the launcher's threads watch them."""

import threading
from pathlib import Path

import pytest

from ctm.apps.forkserver import Service


@pytest.mark.processes
def test_threads_polling_a_service_as_it_exits_all_read_its_exit_code(tmp_path: Path) -> None:
    """The launcher's progress reader and its supervisor poll the same services: each must read the
    exit code the service gave, never the 255 that multiprocessing makes of a status already read."""
    seen: list[int] = []
    services = [Service(["--help"], tmp_path / f"{i}.stdout", tmp_path / f"{i}.stderr") for i in range(4)]

    def watch(service: Service) -> None:
        while (code := service.poll()) is None:
            pass
        seen.append(code)

    watchers = [threading.Thread(target=watch, args=(service,)) for service in services for _ in range(4)]
    for watcher in watchers:
        watcher.start()
    for watcher in watchers:
        watcher.join(timeout=60)
    assert seen == [0] * len(watchers) and [service.wait(5) for service in services] == [0] * len(services)
