"""A blocking client of a policy server on openpi's websocket protocol (the runner's side).

As openpi's ``WebsocketClientPolicy`` (reference/serving.md, Client): ``compression=None``,
``max_size=None``, the optional ``Authorization: Api-Key <key>`` header, the metadata map as the
first frame, one reply per request and a text frame meaning a server error. Departure: openpi's
client retries a refused connection every 5 s for ever; this one gives up after the connect
deadline (``LIBERO_IVRA_SERVER_TIMEOUT_S``, default 10 s) with one line, as the hub client does.
"""

from __future__ import annotations

import os
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI, WebSocketException
from websockets.sync.client import ClientConnection, connect

from libero_ivra.errors import UserError, shorten
from libero_ivra.options import seconds_from_env
from libero_ivra.serving.msgpack_numpy import CodecError, packb, unpackb

CONNECT_TIMEOUT_ENV = "LIBERO_IVRA_SERVER_TIMEOUT_S"
#: How long one reply may take (a first call on a GPU compiles kernels): then the request is an error.
REPLY_TIMEOUT_ENV = "LIBERO_IVRA_SERVER_REPLY_TIMEOUT_S"
#: Where the client reads the API key it sends (the server reads the same name).
API_KEY_ENV = "LIBERO_IVRA_API_KEY"


class ServerError(RuntimeError):
    """No usable reply: the connection broke, the server answered with an error (a text frame) or garbage."""


def check_url(url: str, schemes: tuple[str, ...] = ("ws", "wss", "http", "https")) -> str:
    """``url`` if it is an address of one of ``schemes`` (``ws://HOST:PORT``), else a UserError."""
    scheme, sep, rest = url.partition("://")
    if not (sep and scheme in schemes and rest):
        raise UserError(f"server address {shorten(url)!r} must look like {schemes[0]}://HOST:PORT")
    return url


def check_reachable(url: str) -> None:
    """A UserError, within the connect deadline, when nothing listens at ``url``'s host and port."""
    import socket
    from urllib.parse import urlsplit

    deadline = seconds_from_env(CONNECT_TIMEOUT_ENV, 10.0, 0.1, 600.0)
    parts = urlsplit(url)
    try:
        socket.create_connection((parts.hostname, parts.port or (443 if parts.scheme == "https" else 80)),
                                 timeout=deadline).close()
    except (OSError, ValueError) as e:
        raise UserError(f"cannot reach the policy server at {url} within {deadline:g} s ({type(e).__name__}: {e}); "
                        f"is it running? ({CONNECT_TIMEOUT_ENV} sets the deadline)") from None


class Connection:
    """One connection to a policy server; ``metadata`` is the map the server sent on connect."""

    def __init__(self, url: str, api_key: str | None = None) -> None:
        self.url = check_url(url, ("ws", "wss"))
        deadline = seconds_from_env(CONNECT_TIMEOUT_ENV, 10.0, 0.1, 600.0)
        self._reply_s = seconds_from_env(REPLY_TIMEOUT_ENV, 600.0, 0.1, 86400.0)
        key = os.environ.get(API_KEY_ENV) if api_key is None else api_key
        headers = {"Authorization": f"Api-Key {key}"} if key else None
        try:
            self._ws: ClientConnection = connect(url, compression=None, max_size=None, additional_headers=headers,
                                                 open_timeout=deadline, close_timeout=1)
            self._ws.__enter__()  # held for the connection's life, closed by close(), not by a with block
            first = self._ws.recv(timeout=deadline)
        except InvalidURI:
            raise UserError(f"server address {shorten(url)!r} must look like ws://HOST:PORT") from None
        except InvalidHandshake as e:
            status = getattr(getattr(e, "response", None), "status_code", None)
            if status in (401, 403):
                raise UserError(f"the server at {url} refused the API key (HTTP {status}): set {API_KEY_ENV} "
                                "to the key it was started with") from None
            raise UserError(f"the server at {url} refused the connection ({e})") from None
        except (OSError, TimeoutError, WebSocketException) as e:
            raise UserError(f"cannot reach the policy server at {url} within {deadline:g} s "
                            f"({type(e).__name__}: {e or 'no answer'}); is it running? ({CONNECT_TIMEOUT_ENV} "
                            "sets the deadline)") from None
        try:
            self.metadata = _decode(first, "metadata")
        except ServerError as e:
            self.close()
            raise UserError(f"the server at {url} sent no valid metadata: {e}") from None
        if not isinstance(self.metadata, dict):
            self.close()
            raise UserError(f"the server at {url} sent no metadata map, but a {type(self.metadata).__name__}")

    def infer(self, message: dict[str, Any]) -> Any:
        """Send one request, return the decoded reply; a ServerError when there is none."""
        try:
            self._ws.send(packb(message))
            answer = self._ws.recv(timeout=self._reply_s)
        except TimeoutError:
            self.close()
            raise ServerError(f"the server at {self.url} sent no reply within {self._reply_s:g} s "
                             f"({REPLY_TIMEOUT_ENV})") from None
        except ConnectionClosed as e:
            raise ServerError(f"lost the server at {self.url} ({_closed(e)})") from None
        except OSError as e:
            raise ServerError(f"lost the server at {self.url} ({type(e).__name__}: {e})") from None
        return _decode(answer, "reply")

    @property
    def open(self) -> bool:
        return self._ws.close_code is None

    def close(self) -> None:
        self._ws.close()


def _decode(frame: str | bytes, what: str) -> Any:
    if isinstance(frame, str):  # openpi's server error: the traceback as text, then a close
        lines = [line for line in frame.strip().splitlines() if line.strip()]
        raise ServerError(f"server error: {shorten(lines[-1] if lines else frame, 200)}")
    try:
        return unpackb(frame)
    except CodecError as e:
        raise ServerError(f"the server's {what} is malformed: {e}") from None


def _closed(e: ConnectionClosed) -> str:
    close = e.rcvd
    if close is None:
        return "the connection dropped"
    return f"closed with code {close.code}" + (f": {close.reason}" if close.reason else "")
