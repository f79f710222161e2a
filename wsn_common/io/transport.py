"""The transport interface every shell talks to: publish, subscribe, query, liveliness.

Two implementations: ``wsn_common.io.zenoh_bus.Bus`` (one Zenoh session, used by every process)
and ``wsn_common.io.memory_bus.MemoryBus`` (an in-process network for unit tests of the shells,
no sockets, no Zenoh). A shell is written against ``Transport`` only, so the same node, robot
client or map service runs on either (httpx's injectable transport).

Callbacks run on a transport thread, never on the caller's: a shell must bridge them into its
own loop (``wsn_common.io.inbox.AsyncInbox`` for asyncio, a queue for a thread).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable


@runtime_checkable
class Handle(Protocol):
    """A declared subscriber, queryable, token or publisher; ``undeclare`` ends it."""

    def undeclare(self) -> None: ...


@runtime_checkable
class Publisher(Handle, Protocol):
    """A declared publisher on one key."""

    def put(self, payload: bytes) -> None: ...


QueryHandler = Callable[[str, str], "tuple[bytes, bool] | None"]


@runtime_checkable
class Transport(Protocol):
    """What a shell needs of the network.

    Keys are Zenoh key expressions (``*`` one chunk, ``**`` any number of chunks).
    """

    def publisher(self, key: str, *, command: bool = False, json_payload: bool = False) -> Publisher:
        """A declared publisher. ``command``: real-time priority, no batching (robot commands)."""
        ...

    def put(self, key: str, payload: bytes, *, json_payload: bool = True, command: bool = False) -> None:
        """One publication without declaring a publisher."""
        ...

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> Handle:
        """``callback(key, payload)`` on a transport thread for each sample matching ``key``."""
        ...

    def queryable(self, key: str, handler: QueryHandler) -> Handle:
        """Answer queries on ``key``: ``handler(key, parameters) -> (payload, is_json)`` or None."""
        ...

    def get(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        """Blocking query: the (key, payload) of each successful reply within ``timeout_s``."""
        ...

    def token(self, key: str) -> Handle:
        """Declare a liveliness token; it disappears when undeclared or the transport closes."""
        ...

    def liveliness_subscribe(self, key: str, callback: Callable[[str, bool], None], *,
                             history: bool = True) -> Handle:
        """``callback(key, alive)``: True when a token appears, False when it goes; ``history``
        reports the tokens already there."""
        ...

    def close(self) -> None:
        """Undeclare everything and leave the network (idempotent)."""
        ...
