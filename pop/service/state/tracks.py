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

A request is one ``EVALSHA`` of :data:`MERGE_LUA` (append, dedupe, trim, expire and read
every agent, atomically), or, past ``CALL_POINTS`` new points or ``CALL_AGENTS`` agents, one
per group of whole agents, so that no script holds Redis for long whatever one tenant sends:
every other tenant's call waits behind one group at most (issue 31, finding 2: one script of
1,024 agents x 50 points held Redis 0.6-1.5 s). Per agent, a call reads the held times its
new points span once and writes them with one ``ZADD``. A track comes back as one string,
its members joined by spaces: decoding it is one base64 call, where text members and one
bulk reply per point made reading 32 tracks of 55 points ~15 ms of a session request
(docs/performance.md). Members of the earlier text form ``"t,x,y,heading,vx,vy"`` (empty =
absent) are still read, so replicas of both versions can share a Redis during a rolling
upgrade (the key layout is unchanged; each version runs its own script).

With ``POP_REDIS_CLUSTER`` the client is redis-py's asyncio ``RedisCluster``
(:class:`RedisScripts`): every call's keys carry one hash tag, so each call runs on the node
that owns the session's slot, still in one round trip once the client knows the slot map.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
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


# What one merge call may carry: a request past either is split into several calls, each of
# whole agents, so that one script holds Redis for a bounded time whatever the request's size,
# and every other client of that Redis (another tenant's next frame) waits behind it at most
# that long. A call also stops after the agent at which it has written and read CALL_MEMBERS
# members (tracks already long), and the next call goes on from the agent after it. A call
# takes at most ~20-40 ms inside Redis on a shared 2-core machine at a load of 9
# (bench/cache_script.py), well inside POP_REDIS_TIMEOUT_S's default 0.25 s; a request of
# 1,024 agents x 50 new points takes 26. (Twice these sizes: half the calls, a 1,024 x 50
# request ~35 % faster, but up to twice as long a wait for everyone else.)
CALL_POINTS = 2048
CALL_AGENTS = 128
CALL_MEMBERS = 8192  # 8 tracks of 1,000 points
ZADD_PAIRS = 500  # (score, member) pairs per ZADD: Lua's unpack stops near 8,000 values
MEMBER_CHARS = 64  # base64 of 6 float64: 48 bytes, a multiple of 3, so never padded

MERGE_LUA = """
-- KEYS[1]: the session's agent index; with a tenant budget, KEYS[2] and KEYS[3]: the tenant's
-- usage (hash: session -> bytes, and "*" -> their sum) and its sessions' last writes (zset);
-- then the tracks of the agents this call names.
-- ARGV: ttl_ms, keep_s, max_points, tol_s, track key prefix, context_since, the tenant's
-- budget in bytes (0: none), the session's field in the usage, the bytes of the whole
-- request's new points to check against the budget (0: no check), 1 when this call ends
-- the request (0 when more of its calls follow), m, the m index fields the request's
-- earlier calls named, then per agent of this call: its index field, object type, point
-- count n, its n times (increasing, separated by spaces) and its n members (MEMBER_CHARS
-- characters each, one after the other): two strings an agent, not two a point, which
-- made packing the call in the client cost more than running it.
-- A request is one call, or several (CALL_POINTS): its first checks the budget for all of
-- it, its last reads the context and recounts the session's bytes. A call that has written
-- and read CALL_MEMBERS members stops after the agent at hand (the rest come again in the
-- next call), as if it were not the last. Reply: {held, tracks of the agents it handled,
-- context, how many agents it handled}.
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
local incoming = tonumber(ARGV[9])
local last = ARGV[10] == '1'
local named = {}
local a = 12 + tonumber(ARGV[11])
for i = 12, a - 1 do named[ARGV[i]] = true end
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
  if incoming > 0 and total + incoming > budget then
    redis.call('HSET', usage, '*', total)
    return {-1, total, budget}
  end
end
local held = 0
local out = {}
local added = 0
local work = 0
local handled = 0
for k = first, #KEYS do
  local key = KEYS[k]
  local field = ARGV[a]
  local kind = ARGV[a + 1]
  local n = tonumber(ARGV[a + 2])
  local sent, packed = ARGV[a + 3], ARGV[a + 4]
  a = a + 5
  named[field] = true
  local exists = redis.call('EXISTS', key) == 1
  if exists then held = 1 end
  if n > 0 then
    -- a point within tol of a held one, or of the previous new one kept, is a replay: one
    -- read of the held times the new points span, then one ZADD for all (a call or two per
    -- point made a 1,024 x 50-point request hold Redis 0.7-1.5 s)
    local near = {}
    if exists then
      local first_t = tonumber(string.match(sent, '^%S+'))
      local last_t = tonumber(string.match(sent, '(%S+)%s*$'))
      local found = redis.call('ZRANGEBYSCORE', key, first_t - tol, last_t + tol, 'WITHSCORES')
      for i = 2, #found, 2 do near[#near + 1] = tonumber(found[i]) end
    end
    local scores, fresh = {}, {}  -- the new points kept: their times as sent, their members
    local j, prev, i = 1, nil, 0
    for word in string.gmatch(sent, '%S+') do
      local t = tonumber(word)
      i = i + 1
      while j <= #near and near[j] < t - tol do j = j + 1 end
      if (j > #near or near[j] > t + tol) and (prev == nil or t - prev > tol) then
        scores[#scores + 1] = word
        fresh[#fresh + 1] = string.sub(packed, (i - 1) * MEMBER_CHARS + 1, i * MEMBER_CHARS)
        prev = t
      end
    end
    -- newest first: a small sorted set (a listpack) finds each one's place at its head,
    -- where oldest first would scan the whole set for each (half the cost of a new track)
    local zadd = {}
    for k2 = #fresh, 1, -1 do
      zadd[#zadd + 1] = scores[k2]
      zadd[#zadd + 1] = fresh[k2]
    end
    for k2 = 1, #zadd, 2 * ZADD_PAIRS do
      local upto = math.min(k2 + 2 * ZADD_PAIRS - 1, #zadd)
      added = added + redis.call('ZADD', key, unpack(zadd, k2, upto))
    end
  end
  local newest = redis.call('ZRANGE', key, -1, -1, 'WITHSCORES')
  if #newest > 0 then
    redis.call('ZREMRANGEBYSCORE', key, '-inf', '(' .. (tonumber(newest[2]) - keep))
    redis.call('ZREMRANGEBYRANK', key, 0, -(max_points + 1))
    redis.call('PEXPIRE', key, ttl)
    redis.call('HSET', index, field, now_ms .. ' ' .. kind)
  end
  local members = redis.call('ZRANGE', key, 0, -1)
  out[#out + 1] = table.concat(members, ' ')
  work = work + n + #members
  handled = handled + 1
  if work >= CALL_MEMBERS and k < #KEYS then
    last = false
    break
  end
end
if not last then
  -- the request's next call follows; should it never come, nothing is left without a TTL
  if redis.call('EXISTS', index) == 1 then redis.call('PEXPIRE', index, ttl) end
  if budget > 0 then
    -- what this call added counts at once (trims not taken off): the tenant's other
    -- requests check against it; the request's last call recounts the session exactly
    if added > 0 then
      redis.call('HINCRBY', usage, me, 64 * added)
      redis.call('ZADD', writes, now_ms, me)
    end
    redis.call('HSET', usage, '*', total + 64 * added)
    redis.call('PEXPIRE', usage, ttl)
    redis.call('PEXPIRE', writes, ttl)
  end
  return {held, out, {}, handled}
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
return {held, out, context, handled}
"""
for _name, _value in (("ZADD_PAIRS", ZADD_PAIRS), ("CALL_MEMBERS", CALL_MEMBERS),
                      ("MEMBER_CHARS", MEMBER_CHARS)):  # fmt: skip
    MERGE_LUA = MERGE_LUA.replace(_name, str(_value))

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


# turns of the event loop a call that timed out still gets: when other requests' work kept
# the loop (or the GIL) from reading an answer that had arrived in time, it is read in these
# turns, and the late read is no Redis failure (so no tenant backs off for it)
LATE_TURNS = 10


async def _within(call: Awaitable[Any], timeout_s: float) -> Any:
    """``call``'s result if Redis answered within ``timeout_s``, else TimeoutError."""
    task = asyncio.ensure_future(call)
    await asyncio.wait([task], timeout=timeout_s)
    for _ in range(LATE_TURNS):
        if task.done():
            break
        await asyncio.sleep(0)
    if not task.done():
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        raise TimeoutError(f"no answer within {timeout_s:g} s")
    return task.result()


class RedisScripts:
    """A Redis client for Lua scripts that fails fast: per-call timeout, no client retries,
    and a short back-off. Shared by the track store and the A/B scoreboard.

    After a failure every call of the same ``scope`` (the track store's: the tenant) raises
    ``unavailable`` at once for ``retry_s`` instead of making each caller wait for a dead or
    stalled server; then it tries again, and redis-py reconnects by itself. The back-off is
    per scope so that one tenant's calls that time out (its own huge requests, say) never
    turn another tenant's away: a Redis that is really down costs each tenant one failed
    call per ``retry_s``. With ``cluster`` the client is redis-py's cluster client: it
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
        # no client-side retries: the caller answers without Redis instead. The call's own
        # timeout is :meth:`call`'s; the socket's is a backstop past it, so that it never
        # fires first on an answer that has arrived but was not read yet (see LATE_TURNS)
        options: dict[str, Any] = {
            "socket_timeout": 2 * timeout_s,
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
        # scope -> when its back-off ends; only scopes that failed within retry_s are kept
        self._retry_at: dict[str, float] = {}

    def script(self, lua: str) -> Callable[..., Awaitable[Any]]:
        return self.client.register_script(lua)

    async def call(
        self, script: Callable[..., Awaitable[Any]], keys: list[str], args: list, scope: str = ""
    ) -> Any:
        from redis.exceptions import ConnectionError as RedisConnectionError
        from redis.exceptions import (
            RedisClusterException,
            RedisClusterUnreachableError,
            RedisError,
        )
        from redis.exceptions import TimeoutError as RedisTimeoutError

        if time.monotonic() < self._retry_at.get(scope, 0.0):
            raise self.unavailable("backoff", "waiting before reconnecting")
        error: Exception
        try:
            return await _within(script(keys=keys, args=args), self.timeout_s)
        except (TimeoutError, RedisTimeoutError) as e:
            reason, error = "timeout", e
        except (RedisConnectionError, RedisClusterUnreachableError, OSError) as e:
            reason, error = "connection", e
        # the cluster client's own errors (no node reachable, a slot not covered) are no
        # RedisErrors: without them here a cluster outage would be a 500, not a miss
        except (RedisError, RedisClusterException) as e:
            reason, error = "error", e
        now = time.monotonic()
        self._retry_at = {s: at for s, at in self._retry_at.items() if at > now}
        self._retry_at[scope] = now + self.retry_s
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
    """Redis backend: one round trip per request (a few for a large one), per-call timeout,
    and a short back-off per tenant (:class:`RedisScripts`); ``cluster`` for a Redis Cluster
    (``POP_REDIS_CLUSTER``)."""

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
        """One script call, or several for a large request (:func:`call_size`; a call may
        also stop early, past ``CALL_MEMBERS``): the first checks the tenant's budget for the
        whole request, the last reads the context. Each call's agents are merged atomically,
        the request as a whole is not (a concurrent request of the session may land between
        two calls: every rule holds per agent, and an agent is never split)."""
        index, track_prefix = self.keys(tenant, session)
        keys = [index] + (self.usage_keys(tenant) if self.tenant_max_bytes else [])
        incoming = MEMBER_CHARS * sum(len(u.points) for u in updates)
        common: list[str | int] = [
            max(1, round(self.ttl_s * 1000)),
            repr(HISTORY_S + self.max_gap_s),
            self.max_points,
            repr(TIME_TOL_S),
            track_prefix,
            repr(max(context_since, NO_CUTOFF)),
            self.tenant_max_bytes,
            quote(session, safe=""),
        ]
        tracks: dict[str, StoredTrack] = {}
        held = 0
        earlier: list[str] = []  # the index fields of the agents the earlier calls handled
        pending = updates
        while True:
            group = pending[: call_size(pending)]
            last = len(group) == len(pending)
            fields = [quote(u.agent_id, safe="") for u in group]
            args = common + [
                incoming if not earlier and self.tenant_max_bytes else 0,
                int(last),
                *([len(earlier), *earlier] if last else [0]),
            ]
            for field, update in zip(fields, group, strict=True):
                times = " ".join(map(repr, update.points[:, T].tolist()))
                args += [field, int(update.object_type), len(update.points), times,
                         pack_points(update.points)]  # fmt: skip
            call_keys = keys + [track_prefix + f for f in fields]
            reply = await self._redis.call(self._merge, call_keys, args, tenant)
            if reply[0] == -1:  # this tenant's budget: its request goes on without the cache
                raise TrackStoreUnavailable(
                    "budget",
                    f"tenant {tenant!r} holds {reply[1]} bytes of tracks; its new points would "
                    f"pass POP_REDIS_TENANT_MAX_BYTES ({reply[2]})",
                )
            flag, named, context, handled = reply
            held |= flag
            earlier += fields[:handled]
            for u, p in zip(group[:handled], named, strict=True):
                tracks[u.agent_id] = StoredTrack(u.object_type, decode_points(p))
            pending = pending[handled:]
            if last and not pending:
                break
        for i in range(0, len(context), 3):
            tracks[unquote(context[i])] = StoredTrack(
                int(context[i + 1]), decode_points(context[i + 2])
            )
        return MergeResult(tracks, bool(held))

    async def session(self, tenant: str, session: str) -> dict[str, StoredTrack]:
        index, track_prefix = self.keys(tenant, session)
        flat = await self._redis.call(self._read, [index], [track_prefix], tenant)
        return {
            unquote(flat[i]): StoredTrack(int(flat[i + 1]), decode_points(flat[i + 2]))
            for i in range(0, len(flat), 3)
        }

    async def ping(self) -> bool:
        return await self._redis.ping()

    async def close(self) -> None:
        await self._redis.close()


def call_size(updates: Sequence[TrackUpdate]) -> int:
    """How many of ``updates``' first agents one merge call carries: at most ``CALL_POINTS``
    new points (one agent at least, whatever its points) and ``CALL_AGENTS`` agents."""
    points = 0
    for i, update in enumerate(updates):
        points += len(update.points)
        if i > 0 and (points > CALL_POINTS or i == CALL_AGENTS):
            return i
    return len(updates)


def pack_points(points: np.ndarray) -> str:
    """The track's ZSET members, one per point, one after the other (``MEMBER_CHARS`` each);
    exact (the float64 bytes), so a cached track equals the one a client sent."""
    return base64.b64encode(np.ascontiguousarray(points, "<f8").tobytes()).decode("ascii")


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
