"""A misbehaving client for test_hardening, run as a process of its own (as a real one would be).

``python serve_attacker.py PORT`` sends the bad frames below in turn, each on a fresh connection, until
killed, and prints ``kind<TAB>outcome`` per frame: the close code the server hung up with, or its error reply.
"""

import sys

import numpy as np
from serve_helpers import CAMERAS, client_frame, make_obs
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from incom.serve.wire import packb, unpackb

OVER_CAP_MIB = 128  # what the over-cap frame's header announces; the payload follows 1 MiB at a time


def bad_frames() -> dict[str, bytes]:
    """A 128 MiB header (payload streamed after it), an 8 MiB msgpack bomb, an obs with oversized images."""
    bomb = b"\x98" + (b"\xdc\x04\x00" + (b"\xdc\x04\x00" + b"\x80" * 1024) * 1024) * 8  # 8 Mi empty maps
    huge = dict(make_obs(), images=np.zeros((len(CAMERAS), 3, 1400, 1400), np.uint8))
    return {"over_cap": client_frame(b"", OVER_CAP_MIB * 2**20), "bomb": client_frame(bomb),
            "huge_images": client_frame(packb(huge))}


def send_bad(ws, kind: str, frame: bytes):
    """The server's error reply to ``frame``, or the close code it hung up with."""
    try:
        ws.socket.sendall(frame)
        for _ in range(OVER_CAP_MIB if kind == "over_cap" else 0):  # until the server hangs up
            ws.socket.sendall(bytes(2**20))
    except OSError:
        pass  # the server closed the connection; its close frame says why
    try:
        reply = unpackb(ws.recv(10))
    except ConnectionClosed as e:
        return e.rcvd.code if e.rcvd else None
    return str(reply.get("error", sorted(reply)))[:200]


def main(port: int) -> None:
    frames = bad_frames()
    while True:
        for kind, frame in frames.items():
            with connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None) as ws:
                ws.recv(10)
                print(kind, send_bad(ws, kind, frame), sep="\t", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]))
