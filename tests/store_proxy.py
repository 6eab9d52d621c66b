"""A TCP forwarder on 127.0.0.1 that can take a server away and bring it back: an object store
going down mid-run (connections refused, open ones reset) without losing what it stores, which
stopping and restarting a moto server would (its state goes with it)."""

from __future__ import annotations

import socket
import threading


def _reset(conns: list[socket.socket]) -> None:
    """Shut down and close connections: their peers see them reset."""
    for c in conns:
        try:
            c.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        c.close()


class PausableProxy:
    """Forwards 127.0.0.1:port to 127.0.0.1:target_port. `down()` closes the listening socket and every
    open connection (clients see 'connection refused'); `up()` listens on the same port again. `hang()`
    resets the open connections and accepts new ones without ever answering (a server stopped with
    SIGSTOP, a black-holed network path); `up()` forwards again."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = 0
        self._lock = threading.Lock()
        self._open: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self._hung = False
        self.up()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def hang(self) -> None:
        with self._lock:
            self._hung = True
            conns, self._open = self._open, []
        _reset(conns)

    def up(self) -> None:
        if self._listener is not None:  # hung: answer again, on the same listener
            with self._lock:
                self._hung = False
                conns, self._open = self._open, []
            for c in conns:  # the connections held unanswered: reset, as the server's restart would
                c.close()
            return
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(64)
        self.port = s.getsockname()[1]
        self._listener = s
        threading.Thread(target=self._accept, args=(s,), daemon=True).start()

    def down(self) -> None:
        with self._lock:
            listener, self._listener = self._listener, None
            conns, self._open = self._open, []
        if listener is not None:
            listener.close()
        _reset(conns)

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:  # closed by down()
                return
            with self._lock:
                if self._hung:  # held open, never answered
                    self._open.append(client)
                    continue
            try:
                server = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                client.close()
                continue
            with self._lock:
                if self._listener is not listener:  # went down meanwhile
                    client.close()
                    server.close()
                    return
                self._open += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
