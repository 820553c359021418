"""``--livelink-forward HOST:PORT``: every stream's frames also go to an Unreal Live Link Face source, paced.

The operator names the one target (a client cannot point the server at an address of its choosing). Each frame
leaves at the stream's first audio plus a playout delay (the stream's lookahead and 0.15 s for compute) plus its
own time, so the face in Unreal moves with the audio however the windows happen to finish. The packets are
``speechmesh_client.livelink``'s (the project's Python client, which the server then needs installed: the one
implementation of the format, not a second copy here).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence

import numpy as np

from ..errors import SpeechmeshError

COMPUTE_MARGIN_S = 0.15
_RUNNING: set[asyncio.Task] = set()  # forwarders outlive their stream (as-fast-as-possible streams end first)


class LiveLinkForwardError(SpeechmeshError):
    """The Live Link forward target cannot be used."""

    kind = "bad-livelink-forward"


def parse_target(target: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[IPV6]:PORT`` or a bare host (the port then 11111, Live Link Face's)."""
    if target.startswith("["):
        host, _, port = target[1:].partition("]")
        port = port.removeprefix(":") or "11111"
    elif target.count(":") == 1:
        host, port = target.split(":")
    else:
        host, port = target, "11111"
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LiveLinkForwardError(f"livelink_forward {target!r} is not HOST:PORT (e.g. 192.168.1.20:11111).")
    return host, int(port)


def check_forwarding(target: str) -> None:
    """At start-up: the target parses and the packet format is installed (else a clear error, not a failed stream)."""
    parse_target(target)
    try:
        import speechmesh_client.livelink  # noqa: F401
    except ImportError:
        raise LiveLinkForwardError("livelink_forward needs the speechmesh Python client (pip install clients/python): "
                                   "it holds the Live Link Face packet format.") from None  # fmt: skip


class Forwarder:
    """One stream's frames, sent at their times by a task of their own."""

    def __init__(self, target: str, subject: str, fps: float, names: Sequence[str], delay: float) -> None:
        check_forwarding(target)
        from speechmesh_client.livelink import LiveLinkSender

        host, port = parse_target(target)
        self.sender = LiveLinkSender(host, port, subject=subject, fps=fps)
        self.names, self.delay = list(names), delay
        self.queue: asyncio.Queue = asyncio.Queue()
        self.start: float | None = None
        task = asyncio.ensure_future(self._run())
        _RUNNING.add(task)
        task.add_done_callback(_RUNNING.discard)

    def put(self, first_audio: float | None, frame_time: float, weights: np.ndarray) -> None:
        """Queue a frame; ``first_audio``: when the stream's audio began (``time.monotonic``)."""
        if self.start is None:
            self.start = (first_audio if first_audio is not None else time.monotonic()) + self.delay
        self.queue.put_nowait((frame_time, np.asarray(weights, np.float32)))

    def close(self) -> None:
        self.queue.put_nowait(None)

    async def _run(self) -> None:
        try:
            while (item := await self.queue.get()) is not None:
                frame_time, weights = item
                assert self.start is not None
                wait = self.start + frame_time - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                self.sender.send(weights, self.names)
        finally:
            self.sender.close()
