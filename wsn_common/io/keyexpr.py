"""Zenoh key-expression intersection, for the in-memory transport (pure).

A key expression is ``/``-separated chunks; ``*`` matches exactly one chunk, ``**`` any number
of chunks (zero included). Two expressions intersect when some concrete key matches both.
Chunk-internal wildcards (``a*b``) are not used by this project's protocol and are compared
literally.
"""

from __future__ import annotations

from functools import lru_cache


def intersects(a: str, b: str) -> bool:
    """True when some concrete key matches both key expressions ``a`` and ``b``."""
    return _meet(tuple(a.split("/")), tuple(b.split("/")))


@lru_cache(maxsize=4096)
def _meet(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return all(c == "**" for c in b)
    if not b:
        return all(c == "**" for c in a)
    x, y = a[0], b[0]
    if x == "**":
        # ** takes nothing, or takes b's first chunk and stays
        return _meet(a[1:], b) or _meet(a, b[1:])
    if y == "**":
        return _meet(a, b[1:]) or _meet(a[1:], b)
    if x == "*" or y == "*" or x == y:
        return _meet(a[1:], b[1:])
    return False
