"""A stranger's session on a run's network: it hears what it listens to and acts on each message
from a thread of its own (the tests' attackers: a replayer, a stranger beside the agents)."""

from __future__ import annotations

import queue
import threading
from abc import ABC, abstractmethod

import zenoh

from ctm.runtime.transport import zenoh_config

Heard = tuple[str, bytes, bytes | None]  # key expression, payload, attachment


def heard_of(message: zenoh.Sample | zenoh.Query) -> Heard:
    return (str(message.key_expr), b"" if message.payload is None else message.payload.to_bytes(),
            None if message.attachment is None else message.attachment.to_bytes())


class Eavesdropper(ABC):
    """Connects to `endpoint`; a subclass declares what it listens to (putting `heard_of` each
    message into `self.heard`), calls `start()`, and says in `act` what it does with each."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(zenoh_config(connect=[endpoint], env={}))
        self.heard: queue.SimpleQueue[Heard] = queue.SimpleQueue()
        self.captured: list[Heard] = []
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._listen, daemon=True)

    def start(self) -> None:
        self.thread.start()

    @abstractmethod
    def act(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """What the stranger does with one message it heard."""

    def _listen(self) -> None:
        while not self.stopping.is_set():
            try:
                key, payload, attachment = self.heard.get(timeout=0.05)
            except queue.Empty:
                continue
            self.captured.append((key, payload, attachment))
            self.act(key, payload, attachment)

    def stop(self, timeout: float) -> None:
        self.stopping.set()
        self.thread.join(timeout)
