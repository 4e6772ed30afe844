"""The track cache: each session's agent tracks, kept across calls.

``TrackStore`` has two backends that pass one behaviour suite
(``tests/service/state/test_tracks.py``): :class:`MemoryTrackStore` (the embedded default) and
:class:`RedisTrackStore` (when ``REDIS_URL`` is set). Both keep raw points, not grid steps,
so merging is exact whatever the sampling rate, and both apply the same rules:

- points merge in time order; a point within ``TIME_TOL_S`` of a held one is ignored
  (replays and retries never duplicate history);
- a track keeps the last ``HISTORY_S + max_gap_s`` before its newest point, at most
  ``max_points`` points;
- a track expires ``ttl_s`` after the last request that named its agent (sliding idle TTL);
- a merge returns the named agents' tracks and the session's other live agents whose newest
  point is at or after ``context_since`` (they are context for the model: a client may stream
  only the agents it observed this frame);
- tenants and sessions never share a track.

Redis layout, with ``T`` and ``S`` the URL-quoted tenant and session (so no id can forge a
``:``, ``{`` or ``}``), and ``{T:S}`` the cluster hash tag that keeps a session in one slot::

    pop:trk:{T:S}:<agent>   ZSET  score t, member: base64 of t, x, y, heading, vx, vy as
                                  little-endian float64 (NaN = absent), 64 characters
    pop:idx:{T:S}           HASH  agent -> "<last write, ms, server clock> <object type>"
    pop:use:{use:T}         HASH  S -> the bytes its tracks hold (64 a point), "*" -> the sum
    pop:use:{use:T}:at      ZSET  score: the last write of S (ms), so expired sessions free
                                  their bytes

The last two keep each tenant within ``POP_REDIS_TENANT_MAX_BYTES``: a request whose new
points could take its tenant past it writes nothing, and is answered from the history it
carries (``"cache": "unavailable"``, reason ``budget``), its tenant's alone. They live in the
tenant's own slot, not its sessions', which one script may use on one Redis but not on a
cluster: with ``POP_REDIS_CLUSTER`` there is no per-tenant budget, only Redis's ``maxmemory``.

One request = one ``EVALSHA`` of :data:`MERGE_LUA` (append, dedupe, trim, expire and read
every agent, atomically). A track comes back as one string, its members joined by spaces:
decoding it is one base64 call, where text members and one bulk reply per point made reading
32 tracks of 55 points ~15 ms of a session request (docs/performance.md). Members of the
earlier text form ``"t,x,y,heading,vx,vy"`` (empty = absent) are still read, so replicas of
both versions can share a Redis during a rolling upgrade.

With ``POP_REDIS_CLUSTER`` the client is redis-py's asyncio ``RedisCluster``
(:class:`RedisScripts`): every call's keys carry one hash tag, so each call runs on the node
that owns the session's slot, still in one round trip once the client knows the slot map.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import quote, unquote

import numpy as np

from pop.service.request.resample import (
    HISTORY_S,
    NUM_COLUMNS,
    TIME_TOL_S,
    T,
    empty_track,
    keep_window,
    merge_tracks,
)

log = logging.getLogger(__name__)

NO_CUTOFF = -1e300  # context_since that takes every live agent of the session


@dataclass
class TrackUpdate:
    agent_id: str
    object_type: int
    points: np.ndarray  # (n, 6) sorted by t


@dataclass
class StoredTrack:
    object_type: int
    points: np.ndarray  # (n, 6) sorted by t


@dataclass
class MergeResult:
    tracks: dict[str, StoredTrack]  # the named agents first, in request order, then context
    held_before: bool  # the store contributed: a named agent was held, or context came back


class StoreUnavailable(Exception):
    """A Redis-backed store could not answer in time; ``reason`` labels the metric."""

    what = "store"

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{self.what} unavailable ({reason}){': ' + detail if detail else ''}")


class TrackStoreUnavailable(StoreUnavailable):
    what = "track store"


class TrackStore(Protocol):
    kind: str

    async def merge(
        self, tenant: str, session: str, updates: Sequence[TrackUpdate], context_since: float
    ) -> MergeResult: ...

    async def session(self, tenant: str, session: str) -> dict[str, StoredTrack]:
        """Every live track of a session, read only (no TTL refresh)."""
        ...

    async def ping(self) -> bool: ...

    async def close(self) -> None: ...


@dataclass
class _Track:
    object_type: int
    points: np.ndarray
    written: float  # clock() of the last request that named the agent


@dataclass
class _Session:
    written: float
    agents: dict[str, _Track]
    nbytes: int  # what its tracks hold: track_bytes of each


TRACK_BYTES = 512  # what a track of the memory store holds beside its points (measured ~450)


def track_bytes(points: np.ndarray) -> int:
    return points.nbytes + TRACK_BYTES


class MemoryTrackStore:
    """In-process store for a laptop or a single replica; bounded by TTL, session count and
    bytes: past ``max_bytes`` of tracks (:func:`track_bytes`) the least recently written
    sessions are evicted, each counted by ``on_evict``, so a flood of large sessions costs
    at most ``max_bytes``, not whatever arrives within a TTL."""

    kind = "memory"

    def __init__(
        self,
        ttl_s: float,
        max_gap_s: float,
        max_points: int,
        max_bytes: int,
        max_sessions: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[], None] = lambda: None,
    ) -> None:
        self.ttl_s = ttl_s
        self.max_gap_s = max_gap_s
        self.max_points = max_points
        self.max_bytes = max_bytes
        self.max_sessions = max_sessions
        self.nbytes = 0  # what the sessions held hold
        self._clock = clock
        self._on_evict = on_evict
        # least recently written first, so expiry and eviction pop from the front
        self._sessions: OrderedDict[tuple[str, str], _Session] = OrderedDict()

    async def merge(
        self, tenant: str, session: str, updates: Sequence[TrackUpdate], context_since: float
    ) -> MergeResult:
        now = self._clock()
        self._expire(now)
        entry = self._sessions.pop((tenant, session), None)
        if entry is not None:
            self.nbytes -= entry.nbytes
        agents = self._live(entry, now)
        out: dict[str, StoredTrack] = {}
        held = False
        for update in updates:
            old = agents.get(update.agent_id)
            held |= old is not None
            points, _ = merge_tracks(empty_track() if old is None else old.points, update.points)
            points = keep_window(points, self.max_gap_s, self.max_points)
            if len(points):
                agents[update.agent_id] = _Track(update.object_type, points, now)
            out[update.agent_id] = StoredTrack(update.object_type, points)
        for agent_id, track in agents.items():
            if agent_id not in out and track.points[-1, T] >= context_since:
                out[agent_id] = StoredTrack(track.object_type, track.points)
                held = True
        if agents:
            nbytes = sum(track_bytes(t.points) for t in agents.values())
            self._sessions[(tenant, session)] = _Session(now, agents, nbytes)
            self.nbytes += nbytes
        while len(self._sessions) > self.max_sessions or self.nbytes > self.max_bytes:
            _, evicted = self._sessions.popitem(last=False)
            self.nbytes -= evicted.nbytes
            self._on_evict()
        return MergeResult(out, held)

    async def session(self, tenant: str, session: str) -> dict[str, StoredTrack]:
        agents = self._live(self._sessions.get((tenant, session)), self._clock())
        return {a: StoredTrack(t.object_type, t.points) for a, t in agents.items()}

    async def ping(self) -> bool:
        return True

    async def close(self) -> None:
        self._sessions.clear()
        self.nbytes = 0

    def _live(self, entry: _Session | None, now: float) -> dict[str, _Track]:
        if entry is None:
            return {}
        return {a: t for a, t in entry.agents.items() if now - t.written < self.ttl_s}

    def _expire(self, now: float) -> None:
        while self._sessions:
            key, oldest = next(iter(self._sessions.items()))
            if now - oldest.written < self.ttl_s:
                return
            del self._sessions[key]
            self.nbytes -= oldest.nbytes


MERGE_LUA = """
-- KEYS[1]: the session's agent index; with a tenant budget, KEYS[2] and KEYS[3]: the tenant's
-- usage (hash: session -> bytes, and "*" -> their sum) and its sessions' last writes (zset);
-- then the tracks of the agents the request names.
-- ARGV: ttl_ms, keep_s, max_points, tol_s, track key prefix, context_since, the tenant's
-- budget in bytes (0: none), the session's field in the usage, then per named agent: its
-- index field, object type, point count n, and n pairs (t, member).
-- Context agents are read through the index: their keys carry the session's hash tag, so
-- they live in this slot although they cannot be listed in KEYS before the index is read.
-- A track's bytes are its members' (64 a point). A request whose new points could take its
-- tenant past the budget writes nothing and gets {-1, held bytes, budget}.
local ttl = tonumber(ARGV[1])
local keep = tonumber(ARGV[2])
local max_points = tonumber(ARGV[3])
local tol = tonumber(ARGV[4])
local prefix = ARGV[5]
local since = tonumber(ARGV[6])
local budget = tonumber(ARGV[7])
local me = ARGV[8]
local clock = redis.call('TIME')
local now_ms = tonumber(clock[1]) * 1000 + math.floor(tonumber(clock[2]) / 1000)
local index = KEYS[1]
local first = 2
local usage, writes, total
if budget > 0 then
  usage, writes, first = KEYS[2], KEYS[3], 4
  total = tonumber(redis.call('HGET', usage, '*') or '0')
  -- sessions unwritten for a TTL have expired: their bytes are free again
  for _, gone in ipairs(redis.call('ZRANGEBYSCORE', writes, '-inf', '(' .. (now_ms - ttl))) do
    total = total - tonumber(redis.call('HGET', usage, gone) or '0')
    redis.call('HDEL', usage, gone)
    redis.call('ZREM', writes, gone)
  end
  local incoming = 0
  local a = 9
  for k = first, #KEYS do
    local n = tonumber(ARGV[a + 2])
    incoming = incoming + 64 * n
    a = a + 3 + 2 * n
  end
  if incoming > 0 and total + incoming > budget then
    redis.call('HSET', usage, '*', total)
    return {-1, total, budget}
  end
end
local held = 0
local named = {}
local out = {}
local a = 9
for k = first, #KEYS do
  local key = KEYS[k]
  local field = ARGV[a]
  local kind = ARGV[a + 1]
  local n = tonumber(ARGV[a + 2])
  a = a + 3
  named[field] = true
  if redis.call('EXISTS', key) == 1 then held = 1 end
  for i = 1, n do
    local t = tonumber(ARGV[a])
    if #redis.call('ZRANGEBYSCORE', key, t - tol, t + tol, 'LIMIT', 0, 1) == 0 then
      redis.call('ZADD', key, ARGV[a], ARGV[a + 1])
    end
    a = a + 2
  end
  local newest = redis.call('ZRANGE', key, -1, -1, 'WITHSCORES')
  if #newest > 0 then
    redis.call('ZREMRANGEBYSCORE', key, '-inf', '(' .. (tonumber(newest[2]) - keep))
    redis.call('ZREMRANGEBYRANK', key, 0, -(max_points + 1))
    redis.call('PEXPIRE', key, ttl)
    redis.call('HSET', index, field, now_ms .. ' ' .. kind)
  end
  out[#out + 1] = table.concat(redis.call('ZRANGE', key, 0, -1), ' ')
end
local context = {}
local points = 0
local entries = redis.call('HGETALL', index)
for i = 1, #entries, 2 do
  local field = entries[i]
  local written, kind = string.match(entries[i + 1], '(%d+) (%d+)')
  if tonumber(written) <= now_ms - ttl then
    redis.call('HDEL', index, field)
  else
    if budget > 0 then points = points + redis.call('ZCARD', prefix .. field) end
    if not named[field] then
      local newest = redis.call('ZRANGE', prefix .. field, -1, -1, 'WITHSCORES')
      if #newest > 0 and tonumber(newest[2]) >= since then
        held = 1
        context[#context + 1] = field
        context[#context + 1] = kind
        context[#context + 1] = table.concat(redis.call('ZRANGE', prefix .. field, 0, -1), ' ')
      end
    end
  end
end
if redis.call('EXISTS', index) == 1 then redis.call('PEXPIRE', index, ttl) end
if budget > 0 then
  -- this session's bytes replace what it held before; the usage lives as long as the
  -- tenant's newest session, whose last write is now
  total = total - tonumber(redis.call('HGET', usage, me) or '0') + 64 * points
  if points > 0 then
    redis.call('HSET', usage, me, 64 * points)
    redis.call('ZADD', writes, now_ms, me)
  else
    redis.call('HDEL', usage, me)
    redis.call('ZREM', writes, me)
  end
  redis.call('HSET', usage, '*', total)
  redis.call('PEXPIRE', usage, ttl)
  redis.call('PEXPIRE', writes, ttl)
end
return {held, out, context}
"""

SESSION_LUA = """
-- KEYS[1]: the session's agent index; ARGV[1]: the track key prefix. Read only.
local out = {}
local entries = redis.call('HGETALL', KEYS[1])
for i = 1, #entries, 2 do
  local points = redis.call('ZRANGE', ARGV[1] .. entries[i], 0, -1)
  if #points > 0 then
    out[#out + 1] = entries[i]
    out[#out + 1] = string.match(entries[i + 1], '%d+ (%d+)')
    out[#out + 1] = table.concat(points, ' ')
  end
end
return out
"""


class RedisScripts:
    """A Redis client for Lua scripts that fails fast: per-call timeout, no client retries,
    and a short back-off. Shared by the track store and the A/B scoreboard.

    After a failure every call raises ``unavailable`` at once for ``retry_s`` instead of
    making each caller wait for a dead or stalled server; then it tries again, and redis-py
    reconnects by itself. With ``cluster`` the client is redis-py's cluster client: it
    discovers the nodes from the URL's node and sends each call to the node that owns its
    keys' slot (every call here keeps its keys in one slot).
    """

    def __init__(
        self,
        url: str,
        timeout_s: float,
        retry_s: float,
        cluster: bool = False,
        unavailable: type[StoreUnavailable] = StoreUnavailable,
    ) -> None:
        from redis.asyncio.retry import Retry
        from redis.backoff import NoBackoff

        self.timeout_s = timeout_s
        self.retry_s = retry_s
        self.unavailable = unavailable
        # no client-side retries: the caller answers without Redis instead
        options: dict[str, Any] = {
            "socket_timeout": timeout_s,
            "socket_connect_timeout": timeout_s,
            "retry": Retry(NoBackoff(), 0),
            "decode_responses": True,
        }
        if cluster:
            from redis.asyncio.cluster import RedisCluster
            from redis.exceptions import RedisClusterException

            try:  # connects lazily, like the plain client: a cluster down at start only degrades
                self.client: Any = RedisCluster.from_url(url, **options)
            except RedisClusterException as e:  # e.g. a database other than 0
                raise ValueError(str(e)) from e
        else:
            from redis.asyncio import Redis

            self.client = Redis.from_url(url, **options)
        self._retry_at = 0.0

    def script(self, lua: str) -> Callable[..., Awaitable[Any]]:
        return self.client.register_script(lua)

    async def call(self, script: Callable[..., Awaitable[Any]], keys: list[str], args: list) -> Any:
        from redis.exceptions import ConnectionError as RedisConnectionError
        from redis.exceptions import (
            RedisClusterException,
            RedisClusterUnreachableError,
            RedisError,
        )
        from redis.exceptions import TimeoutError as RedisTimeoutError

        if time.monotonic() < self._retry_at:
            raise self.unavailable("backoff", "waiting before reconnecting")
        error: Exception
        try:
            return await asyncio.wait_for(script(keys=keys, args=args), self.timeout_s)
        except (TimeoutError, RedisTimeoutError) as e:
            reason, error = "timeout", e
        except (RedisConnectionError, RedisClusterUnreachableError, OSError) as e:
            reason, error = "connection", e
        # the cluster client's own errors (no node reachable, a slot not covered) are no
        # RedisErrors: without them here a cluster outage would be a 500, not a miss
        except (RedisError, RedisClusterException) as e:
            reason, error = "error", e
        self._retry_at = time.monotonic() + self.retry_s
        log.warning("%s %s: %s", self.unavailable.what, reason, error)
        raise self.unavailable(reason, str(error)) from error

    async def ping(self) -> bool:
        try:
            return bool(await asyncio.wait_for(self.client.ping(), self.timeout_s))
        except Exception:
            return False

    async def close(self) -> None:
        await self.client.aclose()


class RedisTrackStore:
    """Redis backend: one round trip per request, per-call timeout, and a short back-off
    (:class:`RedisScripts`); ``cluster`` for a Redis Cluster (``POP_REDIS_CLUSTER``)."""

    kind = "redis"

    def __init__(
        self,
        url: str,
        ttl_s: float,
        max_gap_s: float,
        max_points: int,
        timeout_s: float,
        retry_s: float,
        prefix: str = "pop",
        cluster: bool = False,
        tenant_max_bytes: int = 0,
    ) -> None:
        self.ttl_s = ttl_s
        self.max_gap_s = max_gap_s
        self.max_points = max_points
        self.timeout_s = timeout_s
        self.retry_s = retry_s
        self.prefix = prefix
        # a tenant's usage keys are in its own slot, not its sessions': one script cannot
        # touch both on a cluster, so there the budget is Redis's maxmemory alone
        self.tenant_max_bytes = 0 if cluster else tenant_max_bytes
        self._redis = RedisScripts(url, timeout_s, retry_s, cluster, TrackStoreUnavailable)
        self._merge = self._redis.script(MERGE_LUA)
        self._read = self._redis.script(SESSION_LUA)

    def keys(self, tenant: str, session: str) -> tuple[str, str]:
        """(index key, track key prefix) of a session."""
        tag = f"{{{quote(tenant, safe='')}:{quote(session, safe='')}}}"
        return f"{self.prefix}:idx:{tag}", f"{self.prefix}:trk:{tag}:"

    def usage_keys(self, tenant: str) -> list[str]:
        """A tenant's usage (hash) and its sessions' last writes (zset), for its budget."""
        tag = f"{{use:{quote(tenant, safe='')}}}"
        return [f"{self.prefix}:use:{tag}", f"{self.prefix}:use:{tag}:at"]

    async def merge(
        self, tenant: str, session: str, updates: Sequence[TrackUpdate], context_since: float
    ) -> MergeResult:
        index, track_prefix = self.keys(tenant, session)
        keys = [index] + (self.usage_keys(tenant) if self.tenant_max_bytes else [])
        args: list[str | int] = [
            max(1, round(self.ttl_s * 1000)),
            repr(HISTORY_S + self.max_gap_s),
            self.max_points,
            repr(TIME_TOL_S),
            track_prefix,
            repr(max(context_since, NO_CUTOFF)),
            self.tenant_max_bytes,
            quote(session, safe=""),
        ]
        for update in updates:
            field = quote(update.agent_id, safe="")
            keys.append(track_prefix + field)
            args += [field, int(update.object_type), len(update.points)]
            times = update.points[:, T].tolist()
            for t, member in zip(times, encode_points(update.points), strict=True):
                args += [repr(t), member]
        held, named, context = await self._redis.call(self._merge, keys, args)
        if held == -1:  # this tenant's budget: its request goes on without the cache
            raise TrackStoreUnavailable(
                "budget",
                f"tenant {tenant!r} holds {named} bytes of tracks; its new points would pass "
                f"POP_REDIS_TENANT_MAX_BYTES ({context})",
            )
        tracks = {
            u.agent_id: StoredTrack(u.object_type, decode_points(p))
            for u, p in zip(updates, named, strict=True)
        }
        for i in range(0, len(context), 3):
            tracks[unquote(context[i])] = StoredTrack(
                int(context[i + 1]), decode_points(context[i + 2])
            )
        return MergeResult(tracks, bool(held))

    async def session(self, tenant: str, session: str) -> dict[str, StoredTrack]:
        index, track_prefix = self.keys(tenant, session)
        flat = await self._redis.call(self._read, [index], [track_prefix])
        return {
            unquote(flat[i]): StoredTrack(int(flat[i + 1]), decode_points(flat[i + 2]))
            for i in range(0, len(flat), 3)
        }

    async def ping(self) -> bool:
        return await self._redis.ping()

    async def close(self) -> None:
        await self._redis.close()


MEMBER_CHARS = 64  # base64 of 6 float64: 48 bytes, a multiple of 3, so never padded


def encode_points(points: np.ndarray) -> list[str]:
    """One ZSET member per point; exact (the float64 bytes), so a cached track equals the
    one a client sent."""
    text = base64.b64encode(np.ascontiguousarray(points, "<f8").tobytes()).decode("ascii")
    return [text[i : i + MEMBER_CHARS] for i in range(0, len(text), MEMBER_CHARS)]


def decode_points(packed: str) -> np.ndarray:
    """A track as the scripts return it: its members, oldest first, joined by spaces."""
    if not packed:
        return empty_track()
    if "," not in packed:  # b64decode skips the spaces
        raw = np.frombuffer(base64.b64decode(packed), "<f8")
        return raw.reshape(-1, NUM_COLUMNS).astype(np.float64)  # a writable copy
    return np.array([_decode_member(m) for m in packed.split(" ")]).reshape(-1, NUM_COLUMNS)


def _decode_member(member: str) -> np.ndarray:
    if "," in member:  # the earlier text form
        return np.array([float(v) if v else math.nan for v in member.split(",")])
    return np.frombuffer(base64.b64decode(member), "<f8")
