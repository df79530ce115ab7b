"""The live monitor's web server: bokeh's server on 127.0.0.1, one document per browser session.

Why bokeh: its server pushes each session's changes over one WebSocket (``source.stream``
sends only the new points, with a rollover), it draws on a canvas fast enough for
several 10 s windows of 1 kHz data, it exports a whole grid of plots as one PNG in the
browser (SaveTool), and it is already a dependency (the reports' plots), so the monitor
adds no JavaScript, no ASGI stack and no charting library of its own.

The server is bokeh's own parts put together by hand (``bind_sockets``, ``BokehTornado``,
``BaseServer``) rather than ``bokeh.server.server.Server``, so that port 0 (any free port)
works with a WebSocket origin check naming the port actually bound.
"""

from __future__ import annotations

import asyncio
import errno
import threading
from types import TracebackType

from bokeh.application import Application
from bokeh.application.handlers.function import FunctionHandler
from bokeh.document import Document
from bokeh.server.server import BaseServer
from bokeh.server.tornado import BokehTornado
from bokeh.server.util import bind_sockets
from tornado.httpserver import HTTPServer
from tornado.ioloop import IOLoop

from bench.monitor.feed import BusFeed
from bench.monitor.page import DEFAULT_WINDOW_S, MonitorSession
from protocols.errors import ConfigError, SbdsError

#: Address the page is served on unless the user names another (RELIABILITY.md "Security").
DEFAULT_ADDRESS = "127.0.0.1"
#: Default port: bokeh's usual 5006 plus one, so it does not clash with a ``bokeh serve`` (assumed).
DEFAULT_PORT = 5007
#: Longest wait for the server thread to come up or stop [s].
START_TIMEOUT_S = 10.0


class MonitorServerError(SbdsError, OSError):
    """The page cannot be served (port busy, address not on this machine)."""


class MonitorServer:
    """Serve the monitor page for ``feed`` at ``http://ADDRESS:PORT/`` in a thread of its own.

    Parameters
    ----------
    feed : BusFeed
        What every session shows (started by the caller).
    address : str
        Where to listen: 127.0.0.1 unless the user names another.
    port : int
        TCP port; 0 picks a free one (see :attr:`url`).
    bus_label : str
        What the page names as the bus.
    window_s : float
        Each new session's rolling window.

    Raises
    ------
    ConfigError
        ``port`` outside 0..65535.
    """

    def __init__(self, feed: BusFeed, *, address: str = DEFAULT_ADDRESS, port: int = DEFAULT_PORT,
                 bus_label: str = "", window_s: float = DEFAULT_WINDOW_S) -> None:
        if not 0 <= port <= 65535:
            raise ConfigError(f"port {port} out of range; allowed: 0..65535 (0 = any free port)", key="--port")
        self.feed = feed
        self.address = address
        self.port = port
        self.bus_label = bus_label
        self.window_s = window_s
        self._loop: IOLoop | None = None
        self._server: BaseServer | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        """``http://ADDRESS:PORT/`` with the port bound."""
        return f"http://{self.address}:{self.port}/"

    def _make_document(self, doc: Document) -> None:
        MonitorSession(doc, self.feed, bus_label=self.bus_label, window_s=self.window_s)

    def start(self) -> str:
        """Bind the port and serve in a thread; returns :attr:`url`.

        Raises
        ------
        MonitorServerError
            The port is in use, or the address is not one of this machine's.
        """
        if self._thread is not None:
            return self.url
        try:
            sockets, self.port = bind_sockets(self.address, self.port)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise MonitorServerError(f"port {self.port} on {self.address} is in use; allowed: a free port, "
                                         f"or --port 0 for any free one") from exc
            raise MonitorServerError(f"cannot listen on {self.address}:{self.port}: {exc.strerror or exc}; "
                                     f"allowed: an address of this machine (default {DEFAULT_ADDRESS})") from exc
        self._thread = threading.Thread(target=self._serve, args=(sockets,), name="sbds-monitor-http", daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S) or self._error is not None:
            error = self._error
            self.stop()
            raise MonitorServerError(f"monitor page did not start: {error}")
        return self.url

    def _serve(self, sockets: list) -> None:
        asyncio.set_event_loop(asyncio.new_event_loop())
        try:
            loop = IOLoop.current()
            origins = [f"{self.address}:{self.port}", f"localhost:{self.port}", f"127.0.0.1:{self.port}"]
            app = BokehTornado({"/": Application(FunctionHandler(self._make_document))},
                               extra_websocket_origins=origins)
            http = HTTPServer(app, xheaders=False)
            http.add_sockets(sockets)
            self._server = BaseServer(loop, app, http)
            self._server.start()
            self._loop = loop
        except BaseException as exc:  # reported by start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        loop.start()
        loop.close(all_fds=True)

    def stop(self) -> None:
        """Stop serving and join the thread (idempotent)."""
        thread, self._thread = self._thread, None
        loop, server = self._loop, self._server
        self._loop = self._server = None
        if loop is not None and server is not None:
            def shut() -> None:
                server.stop()
                loop.stop()
            loop.add_callback(shut)
        if thread is not None:
            thread.join(START_TIMEOUT_S)
        self._ready.clear()

    def __enter__(self) -> MonitorServer:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
