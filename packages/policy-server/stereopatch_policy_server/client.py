"""A minimal synchronous client of the policy server (the reference for other clients; the
benchmark and the package's tests use it).

``PolicyClient(url, token=...)`` says ``hello`` on connect and keeps what the server announced
(``spec``, ``capabilities``, ``token_layout``, ``limits``); every call sends one request and waits
for its reply. Errors are :class:`~stereopatch_policy_server.protocol.ProtocolError`: the server's
typed errors, ``connection_lost`` when the server goes away (one error, then the client is closed),
``timeout``.
"""

from __future__ import annotations

import itertools
from typing import Any, Mapping, Sequence

import numpy as np

from . import protocol as P
from .token import client_token


class PolicyClient:
    def __init__(self, url: str, token: str | None = None, token_file: str | None = None, *,
                 timeout_s: float = 60.0, connect_timeout_s: float = 10.0, client: str = "stereopatch-policy-client"):
        from websockets.sync.client import connect

        self.url, self.timeout_s = url, float(timeout_s)
        self._ids = itertools.count(1)
        self._closed = False
        try:
            self.ws = connect(url, open_timeout=connect_timeout_s, compression=None, max_size=P.DEFAULT_MAX_REPLY_BYTES,
                              close_timeout=1.0, user_agent_header=None)
        except Exception as e:
            raise P.ProtocolError("connection_lost", f"cannot connect to {url}: {type(e).__name__}: {e}") from None
        try:
            self.hello = self._call(P.hello(client_token(url, token, token_file), client), "hello", None)
        except BaseException:
            self.close()
            raise
        self.spec: dict[str, Any] = self.hello["spec"]
        self.capabilities: list[str] = self.hello["capabilities"]
        self.token_layout: dict[str, Any] | None = self.hello["token_layout"]
        self.limits: P.Limits = self.hello["limits"]
        self.policy: str = self.hello.get("policy", "policy")

    # -- transport --------------------------------------------------------------------------------
    def _call(self, msg: Mapping[str, Any], rtype: str, id: int | None) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        if self._closed:
            raise P.ProtocolError("connection_lost", f"the connection to {self.url} is closed")
        try:
            self.ws.send(P.pack(msg))
            raw = self.ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            self.close()
            raise P.ProtocolError("timeout", f"no reply to {rtype} from {self.url} within {self.timeout_s:g} s",
                                  id) from None
        except ConnectionClosed as e:
            self._closed = True
            rcvd = e.rcvd
            if rcvd is not None and rcvd.code == P.CLOSE_TOO_BIG:
                raise P.ProtocolError("too_large", f"the server closed the connection: {rcvd.reason or 'message too big'}",
                                      id) from None
            why = f" (close {rcvd.code}: {rcvd.reason})" if rcvd is not None and rcvd.reason else ""
            raise P.ProtocolError("connection_lost", f"the policy server at {self.url} went away during "
                                                     f"{rtype}{why}", id) from None
        except OSError as e:
            self._closed = True
            raise P.ProtocolError("connection_lost", f"the policy server at {self.url} went away during {rtype}: "
                                                     f"{e}", id) from None
        reply = P.unpack(raw)
        try:
            return P.check_reply(reply, rtype, id)
        except P.ProtocolError as e:
            if e.fatal:
                self.close()
            raise

    def request(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Send a request built with ``protocol`` (its ``id`` is set here) and return the checked reply."""
        msg = dict(msg)
        msg["id"] = next(self._ids)
        return self._call(msg, msg["type"], msg["id"])

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.ws.send(P.pack(P.bye()))
            except Exception:  # already gone
                pass
        try:
            self.ws.close()
        except Exception:  # already gone
            pass

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- calls ------------------------------------------------------------------------------------
    def infer(self, observations: Sequence[Mapping[str, Any]], seed: int | None = None,
              history: Sequence[Sequence[Mapping[str, Any]]] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """``(actions (B, chunk, A) robot units, normalised or None)``; ``history``: per observation,
        the earlier observations of its rollout (oldest first)."""
        r = self.request(P.infer(0, observations, seed, history))
        return r["actions"], r["actions_normalized"]

    def capture(self, observation: Mapping[str, Any], seed: int | None = None,
                history: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
        return self.request(P.capture(0, observation, seed, history))

    def saliency(self, observation: Mapping[str, Any], seed: int | None = None, units: str = "normalized",
                 history: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
        return self.request(P.saliency(0, observation, seed, units, history))

    def profile(self, observation: Mapping[str, Any], repeats: int = 5) -> dict[str, Any]:
        return self.request(P.profile(0, observation, repeats))

    def reset(self) -> None:
        self.request(P.reset(0))
