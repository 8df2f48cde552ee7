"""A network link's one-way delay on one machine: a TCP relay that holds every byte for a fixed
time in each direction, between the rig's two routers (`maopose up --link-delay-ms`).

Written by hand: Linux's netem needs root and a kernel module that some hosts lack, and no Python
library we know of relays TCP with a delay. Threads rather than asyncio: a sleeping thread wakes
within tens of microseconds, asyncio's timers only to the millisecond."""

import queue
import socket
import threading
import time

CHUNK = 1 << 16


class DelayLine:
    """Listens on 127.0.0.1:`port` and relays each connection to `target` (host, port), every chunk
    delivered `delay_ms` after it arrived, in order, in both directions."""

    def __init__(self, target, delay_ms):
        self.target, self.delay_s = target, delay_ms / 1e3
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.held_s = []  # how long each chunk was held: the delay, plus how late its thread woke
        self.lock = threading.Lock()
        self.sockets = []
        threading.Thread(target=self._accept, daemon=True, name="delay-line").start()

    def _accept(self):
        while True:
            try:
                near, _ = self.server.accept()
            except OSError:  # closed
                return
            try:
                far = socket.create_connection(self.target)
            except OSError:  # the far end is not up: the near end sees its connection close, and redials
                near.close()
                continue
            for s in (near, far):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self.sockets += [near, far]
            self._relay(near, far)
            self._relay(far, near)

    def _relay(self, src, dst):
        held = queue.SimpleQueue()

        def receive():
            while True:
                try:
                    data = src.recv(CHUNK)
                except OSError:
                    data = b""
                held.put((time.monotonic(), data))
                if not data:
                    return

        def send():
            while True:
                arrived, data = held.get()
                if not data:
                    break
                wait = arrived + self.delay_s - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                try:
                    dst.sendall(data)
                except OSError:
                    break
                with self.lock:
                    self.held_s.append(time.monotonic() - arrived)
            try:
                dst.shutdown(socket.SHUT_WR)
            except OSError:
                pass

        threading.Thread(target=receive, daemon=True).start()
        threading.Thread(target=send, daemon=True).start()

    def held(self):
        """Seconds each chunk so far was held."""
        with self.lock:
            return list(self.held_s)

    def close(self):
        self.server.close()
        with self.lock:
            for s in self.sockets:
                s.close()
