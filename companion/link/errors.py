"""What can go wrong on a MAVLink link, with the context as attributes (aiomqtt's ``MqttError``
shape): ``str()`` is one line a CLI can print as it is."""

from __future__ import annotations


class LinkError(Exception):
    """The link cannot do what was asked: not connected, no vehicle, transport failure.

    ``endpoint`` is the connection text (``tcp:127.0.0.1:5760``) when known.
    """

    def __init__(self, message: str, *, endpoint: str | None = None) -> None:
        super().__init__(message)
        self.endpoint = endpoint


class LinkTimeout(LinkError, TimeoutError):
    """Nothing came back in time: ``what`` was awaited for ``timeout_s`` seconds (over
    ``attempts`` sends when the request was repeated); ``hint`` is the likely cause when the
    link knows one (e.g. packets dropped for a wrong signature)."""

    def __init__(self, what: str, timeout_s: float, *, attempts: int = 1,
                 endpoint: str | None = None, hint: str = "") -> None:
        tries = f" after {attempts} attempts" if attempts > 1 else ""
        why = f" ({hint})" if hint else ""
        super().__init__(f"no {what} within {timeout_s:g} s{tries}{why}", endpoint=endpoint)
        self.what = what
        self.timeout_s = timeout_s
        self.attempts = attempts
        self.hint = hint
