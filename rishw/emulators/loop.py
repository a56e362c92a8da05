"""The thread(s) of an emulated front-end: select() over its ports, woken early through a pipe."""

from __future__ import annotations

import os
import select
import threading


class SelectLoop:
    def __init__(self) -> None:
        self.running = False
        self._wake_r, self._wake_w = os.pipe()
        self._threads: list[threading.Thread] = []

    def start_threads(self, *targets: tuple) -> None:
        self.running = True
        for target, name in targets:
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def wake(self) -> None:
        os.write(self._wake_w, b"x")

    def wait(self, fds: list[int], timeout: float | None) -> list[int]:
        """The readable fds among `fds` (a wake-up only ends the wait early)."""
        try:
            readable, _, _ = select.select([self._wake_r] + fds, [], [], timeout)
        except (OSError, ValueError):
            return []  # a port was unplugged under us: go round again
        if self._wake_r in readable:
            os.read(self._wake_r, 4096)
        return [fd for fd in readable if fd != self._wake_r]

    def stop_threads(self) -> None:
        self.running = False
        self.wake()
        for thread in self._threads:
            thread.join(timeout=5)
        os.close(self._wake_r)
        os.close(self._wake_w)
