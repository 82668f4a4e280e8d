#!/usr/bin/env python3
"""One WebSocket client floods a running daemon with 125-byte pings and never reads the pongs.

Prints the daemon's RSS (from /proc) every second, when the daemon closed the socket, and the
growth. Loopback only; stops by itself after --seconds.

    target/release/deeptrack & scripts/ping-flood.py --pid $! --port 8080
"""

import argparse
import base64
import os
import socket
import time


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def ping_frame() -> bytes:
    # FIN + ping, masked, 125 bytes of payload (the largest a control frame may carry)
    mask = os.urandom(4)
    payload = bytes(b ^ mask[i % 4] for i, b in enumerate(b"p" * 125))
    return bytes([0x89, 0x80 | 125]) + mask + payload


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pid", type=int, required=True)
    ap.add_argument("--port", type=int, default=8080)
    ap.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args()
    s = socket.create_connection(("127.0.0.1", a.port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET /v1/ingest HTTP/1.1\r\nHost: 127.0.0.1:{a.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: {key}\r\n\r\n"
        ).encode()
    )
    head = s.recv(4096)
    print("upgrade:", head.split(b"\r\n")[0].decode())
    frame = ping_frame() * 64
    s.setblocking(False)
    start = rss_mib(a.pid)
    t0 = time.time()
    peak, last_print, sent, closed_at = start, t0, 0, None
    while time.time() - t0 < a.seconds:
        try:
            s.send(frame)
            sent += 64
        except BlockingIOError:
            time.sleep(0.001)
        except OSError:
            if closed_at is None:
                closed_at = time.time() - t0
            time.sleep(0.05)
        now = time.time()
        if now - last_print >= 1.0:
            r = rss_mib(a.pid)
            peak = max(peak, r)
            print(f"  t={now - t0:4.1f} s  rss={r:7.1f} MiB  pings sent={sent}")
            last_print = now
    print(f"RSS before {start:.1f} MiB, peak {peak:.1f} MiB (+{peak - start:.1f})")
    print("daemon closed the socket after", f"{closed_at:.2f} s" if closed_at else "-- (never)")


if __name__ == "__main__":
    main()
