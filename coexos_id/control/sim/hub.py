"""socketcand protocol over loopback TCP: the simulated device's bus shared with other processes.

SocketcandHub
    a minimal socketcand (rawmode) server bridging TCP clients to a virtual channel;
SocketcandClient
    the python-can bus ``control --sim`` opens on it: the same protocol as python-can's
    ``socketcand`` interface (which works too, e.g. for other tools), with one write per frame
    and one parse per received chunk, and without that interface's per-frame syscalls and its
    warnings about frames split across TCP reads (normal on a stream).
"""

from __future__ import annotations

import collections
import select
import socket
import threading
import time

import can

from coexos_id.control.sim.vbus import QuickVirtualBus


class SocketcandHub:
    """A minimal socketcand (rawmode) server on 127.0.0.1 bridging clients to a virtual channel.

    The controller in another process connects with python-can's own ``socketcand`` interface
    (``interface="socketcand", host="127.0.0.1", port=PORT, channel=CHANNEL``).  Loopback only:
    it never listens on another address.
    """

    def __init__(self, channel: str, port: int = 29536, host: str = "127.0.0.1"):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the simulated bus listens on the loopback interface only")
        self.channel = channel
        self.bus = QuickVirtualBus(channel)
        self.server = socket.create_server((host, port))
        self.port = self.server.getsockname()[1]
        self.clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True, name="socketcand-accept"),
                         threading.Thread(target=self._from_bus, daemon=True, name="socketcand-bus")]
        for t in self._threads:
            t.start()

    def _accept(self):
        self.server.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True, name="socketcand-client").start()

    def _client(self, conn: socket.socket):
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            conn.sendall(b"< hi >")
            buf = b""
            opened = False
            while not self._stop.is_set():
                chunk = conn.recv(65536)
                if not chunk:
                    break
                *commands, buf = (buf + chunk).split(b">")
                for raw in commands:
                    cmd = raw.decode("ascii", "replace").strip().lstrip("<").strip()
                    if cmd.startswith("open"):
                        conn.sendall(b"< ok >")
                        opened = True
                    elif cmd == "rawmode":
                        conn.sendall(b"< ok >")
                        # python-can's client reads its "< ok >" with one recv(); let it, before frames flow
                        time.sleep(0.05)
                        with self._lock:
                            self.clients.append(conn)
                    elif cmd.startswith("send") and opened:
                        parts = cmd.split()
                        can_id, n = int(parts[1], 16), int(parts[2], 16)
                        data = bytes(int(x, 16) for x in parts[3:3 + n])
                        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=len(parts[1]) > 3)
                        self.bus.send(msg)
                        if len(self.clients) > 1:
                            self._broadcast(msg, exclude=conn)
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self.clients:
                    self.clients.remove(conn)
            conn.close()

    @staticmethod
    def _frame(msg: can.Message, ts: float) -> bytes:
        cid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        return f"< frame {cid} {ts:.6f} {bytes(msg.data).hex().upper()} >".encode()

    def _broadcast(self, msg: can.Message, exclude=None):
        self._send_all(self._frame(msg, time.time()), exclude)

    def _send_all(self, line: bytes, exclude=None):
        with self._lock:
            clients = [c for c in self.clients if c is not exclude]
        for c in clients:
            try:
                c.sendall(line)
            except OSError:
                pass

    def _from_bus(self):
        """Frames of the simulated nodes to every client: what is queued by the time the first
        frame arrives (a SYNC's answer: ~12 frames) goes out in one write."""
        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            batch = []
            while msg is not None:
                if not msg.is_error_frame:
                    batch.append(self._frame(msg, time.time()))
                msg = self.bus.recv(0.0)
            if batch:
                self._send_all(b"".join(batch))

    def close(self):
        self._stop.set()
        self.server.close()
        with self._lock:
            for c in self.clients:
                try:
                    c.close()
                except OSError:
                    pass
        for t in self._threads:
            t.join(timeout=1.0)
        self.bus.shutdown()


class SocketcandClient(can.BusABC):
    """A python-can bus on a socketcand server's channel in rawmode (see the module docstring)."""

    def __init__(self, host: str, port: int, channel: str, timeout_s: float = 5.0, **kwargs):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""
        self._rx: collections.deque = collections.deque()
        try:
            self._expect(b"< hi >")
            self.sock.sendall(f"< open {channel} >".encode())
            self._expect(b"< ok >")
            self.sock.sendall(b"< rawmode >")
            self._expect(b"< ok >")
        except (OSError, can.CanError):
            self.sock.close()
            raise
        self.sock.settimeout(None)
        self.channel = channel
        self.channel_info = f"socketcand {channel}@{host}:{port}"
        super().__init__(channel=channel, **kwargs)

    def _expect(self, reply: bytes) -> None:
        while b">" not in self._buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise can.CanOperationError(f"socketcand server closed the connection (expected {reply!r})")
            self._buf += chunk
        head, self._buf = self._buf.split(b">", 1)
        if head.strip() + b" >" != reply:
            raise can.CanOperationError(f"socketcand server said {head.strip() + b' >'!r}, expected {reply!r}")

    @staticmethod
    def _ascii(msg: can.Message) -> bytes:
        cid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        n = msg.dlc
        return f"< send {cid} {n:X} {bytes(msg.data[:n]).hex(' ')} >".encode()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.sock.sendall(self._ascii(msg))
        except OSError as e:
            raise can.CanOperationError(f"socketcand send failed: {e}") from None

    def send_many(self, msgs: list[can.Message]) -> None:
        """Several frames in one write (the master's RPDOs of a cycle)."""
        try:
            self.sock.sendall(b"".join(self._ascii(m) for m in msgs))
        except OSError as e:
            raise can.CanOperationError(f"socketcand send failed: {e}") from None

    def _recv_internal(self, timeout):
        if not self._rx:
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return None, False
            chunk = self.sock.recv(65536)
            if not chunk:
                raise can.CanOperationError("the socketcand server closed the connection")
            *frames, self._buf = (self._buf + chunk).split(b">")
            for raw in frames:
                parts = raw.split()                  # b"<", b"frame", ID, TIMESTAMP[, DATA]
                if len(parts) >= 4 and parts[1] == b"frame":
                    data = bytearray.fromhex(parts[4].decode()) if len(parts) > 4 else bytearray()
                    self._rx.append(can.Message(timestamp=float(parts[3]), arbitration_id=int(parts[2], 16),
                                                is_extended_id=len(parts[2]) > 3, data=data, dlc=len(data),
                                                channel=self.channel, is_rx=True))
            if not self._rx:
                return None, False
        return self._rx.popleft(), False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self.sock.close()
        except OSError:
            pass
