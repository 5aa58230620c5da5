"""Free loopback ports for tests and the stack launcher."""

from __future__ import annotations

import socket

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A port that is free on 127.0.0.1 for both TCP and UDP right now (the OS picks it).

    There is a window before the caller binds it; callers that lose the race get a clear
    "port in use" error from the component that binds.
    """
    for _attempt in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp:
            tcp.bind((LOOPBACK, 0))
            port = tcp.getsockname()[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
                try:
                    udp.bind((LOOPBACK, port))
                except OSError:
                    continue
                return port
    raise OSError("no port free for both TCP and UDP on 127.0.0.1 after 50 tries")
