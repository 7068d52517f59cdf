"""Run an ASGI app (the proxy or a simulated pool) on uvicorn with uvloop + httptools."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import Any

import uvicorn


def bind_socket(host: str = "127.0.0.1", port: int = 0, backlog: int = 2048) -> socket.socket:
    """A listening TCP socket (port 0: any free port; read it back with ``getsockname``)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(backlog)
    sock.set_inheritable(True)
    return sock


def _config(app: Any, log_level: str = "warning", **kw: Any) -> uvicorn.Config:
    return uvicorn.Config(
        app,
        loop="uvloop",
        http="httptools",
        lifespan="on",
        access_log=False,
        log_level=log_level,
        timeout_graceful_shutdown=kw.pop("timeout_graceful_shutdown", 5),
        backlog=kw.pop("backlog", 2048),
        **kw,
    )


def run(app: Any, host: str, port: int, log_level: str = "warning") -> None:
    """Serve until SIGINT/SIGTERM (blocking; creates its own uvloop event loop)."""
    uvicorn.Server(_config(app, log_level, host=host, port=port)).run()


class ServerHandle:
    """An app served inside the running event loop (tests, the daemon's composition root)."""

    def __init__(
        self, app: Any, host: str = "127.0.0.1", port: int = 0, drain_timeout_s: float = 2.0
    ) -> None:
        """``drain_timeout_s``: how long a graceful :meth:`stop` waits for open requests."""
        self.app = app
        self._sock = bind_socket(host, port)
        self.host, self.port = self._sock.getsockname()[:2]
        self.url = f"http://{self.host}:{self.port}"
        self._server = uvicorn.Server(_config(app, timeout_graceful_shutdown=drain_timeout_s))
        self._server.capture_signals = contextlib.nullcontext  # type: ignore[method-assign]
        self._task: asyncio.Task | None = None

    async def start(self) -> ServerHandle:
        self._task = asyncio.create_task(self._server.serve(sockets=[self._sock]))
        while not self._server.started:
            if self._task.done():
                self._task.result()
                raise RuntimeError("server exited during start-up")
            await asyncio.sleep(0.005)
        return self

    async def stop(self, force: bool = False) -> None:
        """Stop serving; ``force`` skips waiting for open connections and tasks. A handle
        never started still closes its socket (bound at construction)."""
        if self._task is None:
            with contextlib.suppress(OSError):
                self._sock.close()
            return
        self._server.should_exit = True
        self._server.force_exit = self._server.force_exit or force
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self._task = None
        if self._server.force_exit:  # uvicorn leaves open requests running: end them now
            if hasattr(self.app, "cut_requests"):
                self.app.cut_requests = True  # a cut asked for, not an error of the app
            state = self._server.server_state
            for t in list(state.tasks):
                t.cancel()
            for conn in list(state.connections):
                with contextlib.suppress(Exception):
                    conn.transport.close()
        with contextlib.suppress(OSError):
            self._sock.close()

    def hurry(self) -> None:
        """Cut a graceful stop in progress short (open requests are dropped)."""
        self._server.force_exit = True

    async def __aenter__(self) -> ServerHandle:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()
