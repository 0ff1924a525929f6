"""socketcand protocol server: share a virtual bus with other processes over loopback TCP."""

from __future__ import annotations

import socket
import threading
import time

import can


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
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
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
                chunk = conn.recv(4096)
                if not chunk:
                    break
                buf += chunk
                while b">" in buf:
                    raw, buf = buf.split(b">", 1)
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
                        self._broadcast(msg, exclude=conn)
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self.clients:
                    self.clients.remove(conn)
            conn.close()

    def _broadcast(self, msg: can.Message, exclude=None):
        ts = time.time()
        cid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        line = f"< frame {cid} {ts:.6f} {bytes(msg.data).hex().upper()} >".encode()
        with self._lock:
            clients = [c for c in self.clients if c is not exclude]
        for c in clients:
            try:
                c.sendall(line)
            except OSError:
                pass

    def _from_bus(self):
        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            if msg is not None and not msg.is_error_frame:
                self._broadcast(msg)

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
