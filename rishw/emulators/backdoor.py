"""The emulated chamber's backdoor: a local control socket for tests (JSON lines on 127.0.0.1).

Reads the true state (what the surface really shows, every latch with its times) and injects
faults. Each request is one JSON object on a line, each answer too: {"ok": true, ...} or
{"ok": false, "error": "..."}.
"""

from __future__ import annotations

import json
import socket
import socketserver
import threading


class BackdoorServer:
    def __init__(self, handlers: dict, host: str = "127.0.0.1", port: int = 0) -> None:
        self.handlers = handlers
        outer = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                for line in self.rfile:
                    self.wfile.write((json.dumps(outer.dispatch(line)) + "\n").encode())

        socketserver.ThreadingTCPServer.allow_reuse_address = True
        self.server = socketserver.ThreadingTCPServer((host, port), Handler)
        self.server.daemon_threads = True
        self.address = "{}:{}".format(*self.server.server_address)
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="backdoor", daemon=True)

    def dispatch(self, line: bytes) -> dict:
        try:
            request = json.loads(line)
            cmd = request.pop("cmd")
            handler = self.handlers[cmd]
        except (ValueError, KeyError, TypeError, AttributeError):
            return {"ok": False, "error": f"bad request {line[:200]!r}; commands: {', '.join(sorted(self.handlers))}"}
        try:
            return {"ok": True, **(handler(**request) or {})}
        except Exception as exc:  # the backdoor reports, it never dies
            return {"ok": False, "error": f"{cmd}: {type(exc).__name__}: {exc}"}

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class BackdoorClient:
    """For tests and benchmarks: `client.call("state")`, `client.call("corrupt", n=5)`."""

    def __init__(self, address: str, timeout: float = 10.0) -> None:
        host, port = address.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        self.file = self.sock.makefile("rwb")

    def call(self, cmd: str, **args) -> dict:
        self.file.write((json.dumps({"cmd": cmd, **args}) + "\n").encode())
        self.file.flush()
        reply = json.loads(self.file.readline())
        if not reply.pop("ok"):
            raise RuntimeError(reply["error"])
        return reply

    def close(self) -> None:
        self.file.close()
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
