"""Which processors the services of a lockstep run on this machine are given.

A lockstep tick is a chain: the plant steps and puts its State, the controller answers with its
Torque, the plant steps again. The two never compute at once, so one processor serves both, and
each hand-off between them is then a wake-up on the processor that is running, not one of a
processor that went idle (on a virtual machine an idle processor is woken through the hypervisor,
tens of microseconds each way). The recorder, which only collects, gets the other processors
(the README's Speed has the figures).

Runs that share the machine (a campaign's worker processes, test workers, two `ctm run`s) each
take the processor the fewest chains use now. Who uses which is held in the machine's temporary
directory as locks on slot files, one per chain (`ctm-cores/<cpu>.<slot>`): the OS drops a lock
when its holder ends, however it ends, so a killed launcher leaves no processor taken.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from contextlib import ExitStack, contextmanager, suppress
from pathlib import Path
from typing import Iterator

ServiceCpus = dict[str, set[int]]  # service → the processors it may run on
SLOTS = Path(tempfile.gettempdir()) / "ctm-cores"
MOST_CHAINS = 64  # per processor: beyond it a run is left to the OS


def available() -> set[int]:
    """The processors this process may run on (none known where the OS cannot say)."""
    if not hasattr(os, "sched_getaffinity"):
        return set()
    return set(os.sched_getaffinity(0))


@contextmanager
def lockstep_cores(mode: str, cpus: set[int] | None = None, slots: Path = SLOTS) -> Iterator[ServiceCpus | None]:
    """For a run of `mode` whose three services start here: the processors of each, held until the
    run is over (None: leave them to the OS: in realtime, with a single processor, or where the
    slots cannot be used)."""
    cpus = available() if cpus is None else cpus
    if mode != "lockstep" or len(cpus) < 2:
        yield None
        return
    with ExitStack() as held:
        try:
            chain = _take_chain(sorted(cpus), slots, held)
        except OSError:  # a temporary directory this user cannot write: nothing is pinned
            chain = None
        yield None if chain is None else {"plant": {chain}, "controller": {chain}, "recorder": cpus - {chain}}


def _take_chain(cpus: list[int], slots: Path, held: ExitStack) -> int | None:
    """The processor of `cpus` the fewest chains hold now, with a slot of it held (in `held`)."""
    try:
        slots.mkdir()
        os.chmod(slots, 0o1777)  # shared by every user's runs, as the temporary directory is (umask aside)
    except FileExistsError:
        pass
    with _locked(slots / "choosing", fcntl.LOCK_EX):  # one launcher at a time counts and takes
        load = {cpu: _holders(slots, cpu) for cpu in cpus}
        free = [(chains, cpu) for cpu, (chains, slot) in load.items() if slot is not None]
        if not free:
            return None
        chain = min(free)[1]
        held.enter_context(_locked(slots / f"{chain}.{load[chain][1]}", fcntl.LOCK_EX | fcntl.LOCK_NB))
    return chain


def _holders(slots: Path, cpu: int) -> tuple[int, int | None]:
    """How many chains hold `cpu` now, and its first free slot (None: all MOST_CHAINS are held)."""
    chains, free = 0, None
    for slot in range(MOST_CHAINS):
        path = slots / f"{cpu}.{slot}"
        if free is not None and not path.exists():  # beyond every slot ever taken
            break
        try:
            with _locked(path, fcntl.LOCK_EX | fcntl.LOCK_NB):
                free = slot if free is None else free
        except BlockingIOError:
            chains += 1
    return chains, free


@contextmanager
def _locked(path: Path, how: int) -> Iterator[None]:
    fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)  # flock needs no write access: any user may lock
    try:
        fcntl.flock(fd, how)
        yield
    finally:
        os.close(fd)  # the lock goes with its descriptor


def pin(cpus: set[int] | None, pid: int = 0) -> None:
    """Keep process `pid` (0: this one) on `cpus`, where the OS allows it (a process gone, or a
    processor taken away meanwhile, leaves it as it was); threads it starts later inherit them."""
    if cpus and hasattr(os, "sched_setaffinity"):
        with suppress(OSError):
            os.sched_setaffinity(pid, cpus)
