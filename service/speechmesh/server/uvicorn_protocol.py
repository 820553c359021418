"""uvicorn's HTTP/1.1 protocol with a deadline for each request's head: the slowloris guard of ``speechmesh serve``.

Kept apart from the REST app: it is a transport concern (``ServerSettings.uvicorn_options`` passes it to uvicorn),
and it must not drag FastAPI's routes into what the settings import.
"""

from __future__ import annotations

import asyncio
import json

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .problems import PROBLEM_MEDIA_TYPE, problem_body


class HeadTimeoutProtocol(H11Protocol):
    """uvicorn's HTTP/1.1 protocol with a deadline for each request's head (request line and headers).

    uvicorn waits forever for a head that never completes, so a client that opens connections and sends a few
    bytes of headers (slowloris) would hold them all; this answers 408 and closes after ``head_timeout`` s.
    Use it with ``uvicorn.run(..., http=head_timeout_protocol(seconds))`` (ServerSettings.uvicorn_options does).
    """

    head_timeout = 10.0
    _head_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_head_timer()  # the next request's head, on a kept-alive connection

    def handle_events(self) -> None:
        super().handle_events()
        if self.conn.their_state is not h11.IDLE:  # a whole head has arrived
            self._cancel_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.head_timeout, self._head_timed_out)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.conn.their_state is not h11.IDLE or self.transport.is_closing():
            return
        body = json.dumps(problem_body(408, "request-timeout", f"the request's headers did not arrive within "
                                       f"{self.head_timeout:g} s; send the whole request without pauses.")).encode()  # fmt: skip
        head = (f"HTTP/1.1 408 Request Timeout\r\ncontent-type: {PROBLEM_MEDIA_TYPE}\r\ncontent-length: {len(body)}"
                "\r\nconnection: close\r\n\r\n").encode()  # fmt: skip
        self.transport.write(head + body)
        self.transport.close()


def head_timeout_protocol(seconds: float) -> type[HeadTimeoutProtocol]:
    """HeadTimeoutProtocol with its deadline set, as the ``http`` class of uvicorn."""
    return type("HeadTimeoutProtocol", (HeadTimeoutProtocol,), {"head_timeout": float(seconds)})
