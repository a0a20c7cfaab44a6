"""Progress of long host-side loops, reported to whoever listens (the CLI draws a bar).

The library never prints: a loop calls `advance`, which does nothing unless the caller installed
a listener with `reporting`. A context variable, not a parameter threaded through every call,
because the loops sit several layers below the command that wants the bar.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

Listener = Callable[[str, int, int], None]  # (description, completed, total)

_listener: ContextVar[Listener | None] = ContextVar("evagate_progress", default=None)


@contextmanager
def reporting(listener: Listener) -> Iterator[None]:
    token = _listener.set(listener)
    try:
        yield
    finally:
        _listener.reset(token)


def advance(description: str, completed: int, total: int) -> None:
    listener = _listener.get()
    if listener is not None:
        listener(description, completed, total)
