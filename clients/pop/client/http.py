"""The HTTP client of the prediction service: :class:`PredictionClient` (blocking) and
:class:`AsyncPredictionClient` (asyncio), with the same methods.

Both build each call the same way (:class:`_Call`: method, path, body, how to read the
answer) and decide retries the same way (:class:`RetryPolicy`); they differ only in how
they send and sleep. Every call has a timeout; only a 503 (the service cannot answer now,
e.g. models still loading), a connection that failed before anything was sent and, for an
idempotent call (predict, compare, the GETs, a map's PUT), a connection reset or closed
before the answer came (a server that shut down, an idle kept-alive connection it closed
as the request went out) are retried, with capped exponential backoff and jitter,
honouring ``Retry-After``.
"""

from __future__ import annotations

import asyncio
import email.utils
import json
import random
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar
from urllib.parse import quote

import httpx

from pop.client.auth import CertFiles, authorization, ssl_context
from pop.client.types import (
    ABReport,
    Agent,
    CompareResult,
    InternalError,
    Lane,
    MapInfo,
    ModelsResult,
    PredictRequest,
    PredictResult,
    ServiceError,
    Timeout,
    TrafficSignal,
    TransportError,
    Unavailable,
    as_sent,
    error_from_json,
)

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT_S = 10.0
USER_AGENT = "pop-client/0.1"

T = TypeVar("T")
Outcome = httpx.Response | httpx.TransportError
# the connection was reset or closed with no answer: an idempotent call is sent again (its
# first attempt may have run: the service ignores replayed points, a map's PUT is the same)
CONNECTION_LOST = (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError)


@dataclass(frozen=True)
class RetryPolicy:
    """When to send a call again. ``retries`` is the number of attempts after the first;
    the n-th retry waits ``min(max_backoff, backoff * 2**n)`` times a random factor in
    [0.5, 1] (jitter, so that clients refused together do not come back together), or
    what the service's ``Retry-After`` asks; asked for longer than ``max_backoff``, the
    client gives up at once rather than hammer a service that said it needs time."""

    retries: int = 3
    backoff: float = 0.2
    max_backoff: float = 5.0

    def delay(self, attempt: int, outcome: Outcome, idempotent: bool = False) -> float | None:
        """Seconds to wait before attempt ``attempt + 1``, or None: do not retry.
        ``idempotent``: the call may be sent again after a lost connection."""
        if attempt >= self.retries:
            return None
        if isinstance(outcome, httpx.Response):
            # 503 is the only answer that means "the same request may work later": the
            # service refuses it before touching the cache (and replayed points are ignored
            # anyway), so resending it is safe. 4xx will fail again; other 5xx may have run.
            if outcome.status_code != 503:
                return None
            asked = retry_after_s(outcome.headers.get("retry-after"))
            if asked is not None:
                return asked if asked <= self.max_backoff else None
        elif not isinstance(outcome, httpx.ConnectError | httpx.ConnectTimeout) and not (
            idempotent and isinstance(outcome, CONNECTION_LOST)
        ):
            # a read timeout, or a reset connection of a call that must not run twice: the
            # service may be running the request
            return None
        return self.backoff_s(attempt)

    def backoff_s(self, attempt: int) -> float:
        """The jittered exponential wait before retry ``attempt + 1`` (every transport)."""
        return min(self.max_backoff, self.backoff * 2**attempt) * random.uniform(0.5, 1.0)


def retry_after_s(value: str | None, now: float | None = None) -> float | None:
    """A ``Retry-After`` header (delay seconds or an HTTP date) as seconds from now."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None  # unparseable: fall back to our own backoff
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


@dataclass(frozen=True)
class _Call(Generic[T]):
    """One API call, transport-free: what to send, and how to read a successful answer."""

    method: str
    path: str
    parse: Callable[[Any], T]  # the decoded JSON body (None when empty) → the result
    body: Any = None
    expect: tuple[int, ...] = (200,)
    from_agents: bool = False  # the body's agents are Agent.to_json(): errors name history
    idempotent: bool = True  # may be sent again after a lost connection (RetryPolicy.delay)

    def content(self) -> bytes | None:
        if self.body is None:
            return None
        # allow_nan: a NaN or an infinity goes to the service, whose validation names the
        # field that holds it (httpx's own encoder refuses it with a bare ValueError)
        return json.dumps(self.body, allow_nan=True).encode()

    def headers(self) -> dict[str, str]:
        return {"content-type": "application/json"} if self.body is not None else {}

    def finish(self, outcome: Outcome, url: str, timeout: float) -> T:
        """The result of the last attempt, or the error it is."""
        if isinstance(outcome, httpx.TimeoutException):
            raise Timeout(
                f"{self.method} {url}{self.path}: no answer within {timeout:g} s",
                status="transport",
            ) from outcome
        if isinstance(outcome, httpx.TransportError):
            raise TransportError(
                f"{self.method} {url}{self.path}: {type(outcome).__name__}: {outcome}",
                status="transport",
            ) from outcome
        data = _decode(outcome)
        if outcome.status_code not in self.expect:
            error = error_from_json(
                outcome.status_code, data, outcome.text[:200] or outcome.reason_phrase
            )
            raise as_sent(error) if self.from_agents else error
        if outcome.content and data is _UNDECODABLE:
            raise InternalError(
                f"{self.method} {self.path}: the answer is not JSON", status=outcome.status_code
            )
        return self.parse(None if data is _UNDECODABLE else data)


_UNDECODABLE = object()


def _decode(response: httpx.Response) -> Any:
    if not response.content:
        return _UNDECODABLE
    try:
        return response.json()
    except ValueError:
        return _UNDECODABLE


# -- the calls, shared by both clients -------------------------------------------------------


def _map_path(map_id: str) -> str:
    return "/v1/maps/" + quote(map_id, safe="")


def _predict(path: str, parse: Callable[[Any], T], request: PredictRequest) -> _Call[T]:
    return _Call("POST", path, parse, body=request.to_json(), from_agents=True)


def _request(
    agents: Sequence[Agent],
    model: str | None,
    session_id: str | None,
    timestamp: float | None,
    lanes: Sequence[Lane] | None,
    map_id: str | None,
    num_modes: int | None,
    point_outputs: Sequence[str] = (),
    answer_shape: str | None = None,
    traffic_signals: Sequence[TrafficSignal] = (),
) -> PredictRequest:
    return PredictRequest(
        agents=tuple(agents),
        model=model,
        session_id=session_id,
        timestamp=timestamp,
        lanes=None if lanes is None else tuple(lanes),
        map_id=map_id,
        num_modes=num_modes,
        point_outputs=tuple(point_outputs),
        answer_shape=answer_shape,
        traffic_signals=tuple(traffic_signals),
    )


def _predict_json(body: Mapping[str, Any]) -> _Call[dict[str, Any]]:
    return _Call("POST", "/v1/predict", dict, body=dict(body))


def _models() -> _Call[ModelsResult]:
    return _Call("GET", "/v1/models", ModelsResult.from_json)


def _put_map(map_id: str, lanes: Sequence[Lane]) -> _Call[MapInfo]:
    body = {"lanes": [lane.to_json() for lane in lanes]}
    return _Call("PUT", _map_path(map_id), MapInfo.from_json, body=body, expect=(200, 201))


def _get_map(map_id: str) -> _Call[MapInfo]:
    return _Call("GET", _map_path(map_id), MapInfo.from_json)


def _delete_map(map_id: str) -> _Call[None]:
    # not idempotent here: a retried DELETE that had run would answer 404
    return _Call("DELETE", _map_path(map_id), lambda _: None, expect=(204,), idempotent=False)


def _ab_report() -> _Call[ABReport]:
    return _Call("GET", "/v1/ab/report", ABReport.from_json)


def _readiness(outcome: Outcome) -> tuple[bool, str]:
    """Ready or not, and why not, from a ``/readyz`` attempt."""
    if isinstance(outcome, httpx.TransportError):
        return False, f"{type(outcome).__name__}: {outcome}"
    if outcome.status_code == 200:
        return True, "ready"
    body = _decode(outcome)
    if not isinstance(body, Mapping):
        return False, f"HTTP {outcome.status_code}"
    errors = [
        f"{name}: {m.get('error')}"
        for name, m in (body.get("models") or {}).items()
        if isinstance(m, Mapping) and m.get("error")
    ]
    return False, "; ".join([str(body.get("status", outcome.status_code)), *errors])


def _http_options(
    base_url: str,
    timeout: float,
    headers: Mapping[str, str] | None,
    api_key: str | None,
    ca_file: str | Path | None = None,
    client_cert: CertFiles | None = None,
) -> dict[str, Any]:
    options: dict[str, Any] = {
        "base_url": base_url.rstrip("/"),
        "timeout": httpx.Timeout(timeout),
        "headers": {"user-agent": USER_AGENT, **authorization(api_key), **(headers or {})},
    }
    if ca_file is not None or client_cert is not None:
        options["verify"] = ssl_context(ca_file, client_cert)
    return options


# -- the clients ---------------------------------------------------------------------------


class PredictionClient:
    """A blocking client of the prediction service's HTTP API.

    ``timeout`` (s) bounds every phase of every call (connect, send, each read);
    ``retries``, ``backoff`` and ``max_backoff`` set the :class:`RetryPolicy`; ``headers``
    go with every call (e.g. the tenant header); ``api_key`` (else ``$POP_API_KEY``) goes as
    ``Authorization: Bearer``. For an ``https://`` URL, ``ca_file`` trusts that CA instead of
    the system's, and ``client_cert`` (certificate, key: PEM files) answers a server that asks
    for one (mutual TLS). Use it as a context manager or ``close()`` it.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        timeout: float = DEFAULT_TIMEOUT_S,
        retries: int = 3,
        backoff: float = 0.2,
        max_backoff: float = 5.0,
        headers: Mapping[str, str] | None = None,
        api_key: str | None = None,
        ca_file: str | Path | None = None,
        client_cert: CertFiles | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.timeout = timeout
        self.retry = RetryPolicy(retries, backoff, max_backoff)
        self._http = httpx.Client(
            **_http_options(base_url, timeout, headers, api_key, ca_file, client_cert)
        )

    def __enter__(self) -> PredictionClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, call: _Call[T]) -> T:
        attempt = 0
        while True:
            outcome: Outcome
            try:
                outcome = self._http.request(
                    call.method, call.path, content=call.content(), headers=call.headers()
                )
            except httpx.TransportError as e:
                outcome = e
            delay = self.retry.delay(attempt, outcome, call.idempotent)
            if delay is None:
                return call.finish(outcome, self.base_url, self.timeout)
            time.sleep(delay)
            attempt += 1

    def predict(
        self,
        agents: Sequence[Agent],
        *,
        model: str | None = None,
        session_id: str | None = None,
        timestamp: float | None = None,
        lanes: Sequence[Lane] | None = None,
        map_id: str | None = None,
        num_modes: int | None = None,
        point_outputs: Sequence[str] = (),
        answer_shape: str | None = None,
        traffic_signals: Sequence[TrafficSignal] = (),
    ) -> PredictResult:
        """Trajectories for the agents with ``predict=True`` (``POST /v1/predict``).
        ``point_outputs``: any of ``"heading"``, ``"covariance"`` (each mode's ``heading``
        and ``covariance``); ``answer_shape="autoware"``: the agents as Autoware's
        ``PredictedObject`` (``result.objects``) instead of ``predictions``;
        ``traffic_signals``: the states of the map's lanes (:class:`TrafficSignal`)."""
        request = _request(
            agents, model, session_id, timestamp, lanes, map_id, num_modes, point_outputs,
            answer_shape, traffic_signals,
        )  # fmt: skip
        return self._send(_predict("/v1/predict", PredictResult.from_json, request))

    def predict_json(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """``POST /v1/predict`` with a public request body as is, its answer as is: for
        tools that hold the JSON already (request files, logged requests)."""
        return self._send(_predict_json(body))

    def compare(
        self,
        agents: Sequence[Agent],
        *,
        session_id: str | None = None,
        timestamp: float | None = None,
        lanes: Sequence[Lane] | None = None,
        map_id: str | None = None,
        num_modes: int | None = None,
        point_outputs: Sequence[str] = (),
    ) -> CompareResult:
        """Every served model on the same input (``POST /v1/compare``)."""
        request = _request(
            agents, None, session_id, timestamp, lanes, map_id, num_modes, point_outputs
        )
        return self._send(_predict("/v1/compare", CompareResult.from_json, request))

    def models(self) -> ModelsResult:
        return self._send(_models())

    def put_map(self, map_id: str, lanes: Sequence[Lane]) -> MapInfo:
        """Register or replace a lane map that requests then name by ``map_id``."""
        return self._send(_put_map(map_id, lanes))

    def get_map(self, map_id: str) -> MapInfo:
        return self._send(_get_map(map_id))

    def delete_map(self, map_id: str) -> None:
        self._send(_delete_map(map_id))

    def ab_report(self) -> ABReport:
        return self._send(_ab_report())

    def _readiness(self) -> tuple[bool, str]:
        try:
            return _readiness(self._http.get("/readyz"))
        except httpx.TransportError as e:
            return _readiness(e)

    def ready(self) -> bool:
        """Whether every model is loaded and warm (False too when unreachable)."""
        return self._readiness()[0]

    def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> None:
        """Poll ``/readyz`` until ready; :class:`Unavailable` (saying why) after ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            ok, reason = self._readiness()
            if ok:
                return
            if time.monotonic() + interval > deadline:
                raise _not_ready(self.base_url, timeout, reason)
            time.sleep(interval)


class AsyncPredictionClient:
    """The asyncio twin of :class:`PredictionClient`: the same arguments and methods, each
    a coroutine. Use it as an async context manager or ``await close()``."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        timeout: float = DEFAULT_TIMEOUT_S,
        retries: int = 3,
        backoff: float = 0.2,
        max_backoff: float = 5.0,
        headers: Mapping[str, str] | None = None,
        api_key: str | None = None,
        ca_file: str | Path | None = None,
        client_cert: CertFiles | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.timeout = timeout
        self.retry = RetryPolicy(retries, backoff, max_backoff)
        self._http = httpx.AsyncClient(
            **_http_options(base_url, timeout, headers, api_key, ca_file, client_cert)
        )

    async def __aenter__(self) -> AsyncPredictionClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _send(self, call: _Call[T]) -> T:
        attempt = 0
        while True:
            outcome: Outcome
            try:
                outcome = await self._http.request(
                    call.method, call.path, content=call.content(), headers=call.headers()
                )
            except httpx.TransportError as e:
                outcome = e
            delay = self.retry.delay(attempt, outcome, call.idempotent)
            if delay is None:
                return call.finish(outcome, self.base_url, self.timeout)
            await asyncio.sleep(delay)
            attempt += 1

    async def predict(
        self,
        agents: Sequence[Agent],
        *,
        model: str | None = None,
        session_id: str | None = None,
        timestamp: float | None = None,
        lanes: Sequence[Lane] | None = None,
        map_id: str | None = None,
        num_modes: int | None = None,
        point_outputs: Sequence[str] = (),
        answer_shape: str | None = None,
        traffic_signals: Sequence[TrafficSignal] = (),
    ) -> PredictResult:
        request = _request(
            agents, model, session_id, timestamp, lanes, map_id, num_modes, point_outputs,
            answer_shape, traffic_signals,
        )  # fmt: skip
        return await self._send(_predict("/v1/predict", PredictResult.from_json, request))

    async def predict_json(self, body: Mapping[str, Any]) -> dict[str, Any]:
        return await self._send(_predict_json(body))

    async def compare(
        self,
        agents: Sequence[Agent],
        *,
        session_id: str | None = None,
        timestamp: float | None = None,
        lanes: Sequence[Lane] | None = None,
        map_id: str | None = None,
        num_modes: int | None = None,
        point_outputs: Sequence[str] = (),
    ) -> CompareResult:
        request = _request(
            agents, None, session_id, timestamp, lanes, map_id, num_modes, point_outputs
        )
        return await self._send(_predict("/v1/compare", CompareResult.from_json, request))

    async def models(self) -> ModelsResult:
        return await self._send(_models())

    async def put_map(self, map_id: str, lanes: Sequence[Lane]) -> MapInfo:
        return await self._send(_put_map(map_id, lanes))

    async def get_map(self, map_id: str) -> MapInfo:
        return await self._send(_get_map(map_id))

    async def delete_map(self, map_id: str) -> None:
        await self._send(_delete_map(map_id))

    async def ab_report(self) -> ABReport:
        return await self._send(_ab_report())

    async def _readiness(self) -> tuple[bool, str]:
        try:
            return _readiness(await self._http.get("/readyz"))
        except httpx.TransportError as e:
            return _readiness(e)

    async def ready(self) -> bool:
        return (await self._readiness())[0]

    async def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> None:
        deadline = time.monotonic() + timeout
        while True:
            ok, reason = await self._readiness()
            if ok:
                return
            if time.monotonic() + interval > deadline:
                raise _not_ready(self.base_url, timeout, reason)
            await asyncio.sleep(interval)


def _not_ready(url: str, timeout: float, reason: str) -> ServiceError:
    return Unavailable(
        f"{url} not ready after {timeout:g} s: {reason}", status=503, code="not_ready"
    )
