"""Reaching a Ray cluster before Ray does: `ray.init(address=...)` keeps retrying an
address where no Ray head listens for a long time, so an explicit address is first
opened as a plain TCP connection with a bounded timeout and a wrong one fails at once
with an error that names it."""

from __future__ import annotations

import os
import socket
import threading
from typing import Optional
from urllib.parse import urlsplit

#: Seconds to wait for the head's port to accept a connection (name lookup included);
#: `$CTBOT_RAY_CONNECT_TIMEOUT` overrides it.
CONNECT_TIMEOUT_S = 5.0

#: Default ports: the GCS of `ray start --head`, and Ray Client (`ray://`).
GCS_PORT = 6379
CLIENT_PORT = 10001


def connect_timeout() -> float:
    """The connect timeout (s): `$CTBOT_RAY_CONNECT_TIMEOUT`, else `CONNECT_TIMEOUT_S`."""
    raw = os.environ.get("CTBOT_RAY_CONNECT_TIMEOUT")
    if raw is None:
        return CONNECT_TIMEOUT_S
    try:
        t = float(raw)
    except ValueError:
        t = -1.0
    if not t > 0 or t == float("inf"):
        raise ValueError(f"CTBOT_RAY_CONNECT_TIMEOUT must be a number of seconds > 0, got {raw!r}")
    return t


def head_endpoint(address: str) -> Optional[tuple[str, int]]:
    """The (host, port) an address names: `ray://HOST[:PORT]` (Ray Client, port 10001)
    or `HOST[:PORT]` (the GCS, port 6379); None for "local" and "auto", which Ray
    resolves itself on this machine. A malformed address is a ValueError."""
    if address in ("local", "auto"):
        return None
    client = address.startswith("ray://")
    rest = address[len("ray://") :] if client else address
    try:
        parts = urlsplit("//" + rest)
        host, port = parts.hostname, parts.port
    except ValueError as e:
        raise ValueError(f"bad Ray address {address!r}: {e}") from None
    if not host or parts.path or parts.query or parts.fragment or parts.username:
        raise ValueError(
            f"bad Ray address {address!r}: expected HOST[:PORT] or ray://HOST[:PORT], "
            "'auto' or 'local'"
        )
    return host, port if port is not None else (CLIENT_PORT if client else GCS_PORT)


def check_reachable(address: str, timeout: Optional[float] = None) -> None:
    """Raises RuntimeError unless the Ray head `address` names accepts a TCP connection
    within `timeout` seconds (default `connect_timeout()`); nothing for "local"/"auto"."""
    endpoint = head_endpoint(address)
    if endpoint is None:
        return
    timeout = connect_timeout() if timeout is None else timeout
    host, port = endpoint
    outcome: list[BaseException | None] = []

    def attempt() -> None:
        try:
            socket.create_connection((host, port), timeout=timeout).close()
            outcome.append(None)
        except OSError as e:
            outcome.append(e)

    # The name lookup has no timeout of its own: the attempt runs on a thread we stop
    # waiting for.
    t = threading.Thread(target=attempt, name="ray-connect-check", daemon=True)
    t.start()
    t.join(timeout)
    if outcome and outcome[0] is None:
        return
    why = f"{outcome[0]}" if outcome else f"no answer within {timeout:g} s"
    raise RuntimeError(
        f"cannot reach the Ray cluster at {address} ({host}:{port}): {why}. "
        "Is `ray start --head` running there? Check --ray / $RAY_ADDRESS, or run without "
        "Ray (--local)"
    )
