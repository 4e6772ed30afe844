"""Where the replicas' A/B tallies meet (:mod:`pop.service.request.ab` publishes and reads them).

A scoreboard applies each replica's publication once (it carries the replica's sequence
number; a retry after a timeout, which may hide a call that ran, adds nothing) and reads a
tenant's totals per model and the sum of the pending counts of the replicas that published
within ``PENDING_TTL_S`` (a replica that dies stops counting). :class:`MemoryScoreBoard`
serves one process (no ``REDIS_URL``); :class:`RedisScoreBoard` the fleet, one script call
per publication or read, through :class:`pop.service.state.tracks.RedisScripts` (plain or cluster).

Redis layout, per tenant, ``T`` the URL-quoted tenant and ``{ab:T}`` the cluster hash tag
(so each call's keys are in one slot), every key expiring ``SHARED_TTL_S`` after the
tenant's last publication::

    pop:ab:{ab:T}:tot          HASH  "<model>:requests|scored|unscorable" (int),
                                     "<model>:min_ade|min_fde|top_ade|top_fde" (float sums)
    pop:ab:{ab:T}:rep          HASH  replica -> "<server ms> <last seq> <model>=<pending>,..."
    pop:ab:{ab:T}:lat:<model>  LIST  the fleet's newest LATENCY_WINDOW latencies (s)
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol
from urllib.parse import quote, unquote

from pop.service.state.tracks import RedisScripts, StoreUnavailable

LATENCY_WINDOW = 10_000  # latencies kept per arm (per tenant) for the percentiles
SCORES = ("min_ade", "min_fde", "top_ade", "top_fde")
COUNTS = ("requests", "scored", "unscorable")
PENDING_TTL_S = 10.0  # a replica's pending count is summed this long after its last flush
SHARED_TTL_S = 7 * 24 * 3600.0  # a tenant's shared totals live this long after its last flush


@dataclass
class Tally:
    """One arm's additive totals: counts, score sums, the newest latencies (s)."""

    requests: int = 0
    scored: int = 0
    unscorable: int = 0
    sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(SCORES, 0.0))
    latencies: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_WINDOW))

    def add(self, other: Tally) -> None:
        self.requests += other.requests
        self.scored += other.scored
        self.unscorable += other.unscorable
        for name in SCORES:
            self.sums[name] += other.sums[name]
        self.latencies.extend(other.latencies)

    def copy(self) -> Tally:
        out = Tally()
        out.add(self)
        return out


class ScoreBoardUnavailable(StoreUnavailable):
    what = "A/B scoreboard"


class ScoreBoard(Protocol):
    """Where replicas' tallies meet. ``publish`` applies a replica's publication once (a
    repeated ``seq`` adds nothing, but still refreshes its pending counts); ``read`` gives a
    tenant's totals per model and the pending counts summed over the live replicas."""

    kind: str

    async def publish(
        self,
        replica: str,
        seq: int,
        tenant: str,
        deltas: Mapping[str, Tally],
        pending: Mapping[str, int],
    ) -> None: ...

    async def read(
        self, tenant: str, models: Sequence[str]
    ) -> tuple[dict[str, Tally], dict[str, int]]: ...

    async def close(self) -> None: ...


class MemoryScoreBoard:
    """The scoreboard of one process (no ``REDIS_URL``); scorers sharing one instance share
    their totals, like replicas sharing a Redis."""

    kind = "memory"

    def __init__(
        self, pending_ttl_s: float = PENDING_TTL_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.pending_ttl_s = pending_ttl_s
        self._clock = clock
        self._totals: dict[tuple[str, str], Tally] = {}
        # (tenant, replica) -> (written, last seq applied, pending per model)
        self._replicas: dict[tuple[str, str], tuple[float, int, dict[str, int]]] = {}

    async def publish(
        self,
        replica: str,
        seq: int,
        tenant: str,
        deltas: Mapping[str, Tally],
        pending: Mapping[str, int],
    ) -> None:
        _, last, _ = self._replicas.get((tenant, replica), (0.0, -1, {}))
        if seq > last:
            for model, delta in deltas.items():
                self._totals.setdefault((tenant, model), Tally()).add(delta)
            last = seq
        self._replicas[(tenant, replica)] = (self._clock(), last, dict(pending))

    async def read(
        self, tenant: str, models: Sequence[str]
    ) -> tuple[dict[str, Tally], dict[str, int]]:
        totals: dict[str, Tally] = {}
        for (t, model), tally in self._totals.items():
            if t == tenant:
                totals[model] = copy = Tally()
                copy.add(tally)
        pending: dict[str, int] = {}
        now = self._clock()
        for (t, _), (written, _, counts) in self._replicas.items():
            if t == tenant and now - written <= self.pending_ttl_s:
                for model, n in counts.items():
                    pending[model] = pending.get(model, 0) + n
        return totals, pending

    async def close(self) -> None:
        return None


PUBLISH_LUA = """
-- KEYS: the totals hash, the replicas hash, then the latency lists ARGV fills.
-- ARGV: replica, seq, ttl_ms, window, pending ("<model>=<n>,..."), then the number of
-- integer fields and their (field, increment) pairs, the same for float fields, then per
-- latency list the number of values and the values.
local tot, rep = KEYS[1], KEYS[2]
local replica, seq = ARGV[1], tonumber(ARGV[2])
local ttl, window = tonumber(ARGV[3]), tonumber(ARGV[4])
local clock = redis.call('TIME')
local now_ms = tonumber(clock[1]) * 1000 + math.floor(tonumber(clock[2]) / 1000)
local last = -1
local old = redis.call('HGET', rep, replica)
if old then last = tonumber(string.match(old, '^%d+ (%-?%d+)')) end
if seq > last then
  -- a publication not applied yet (a retry after a timeout that hid a success is not)
  last = seq
  local a = 6
  local n = tonumber(ARGV[a])
  a = a + 1
  for i = 1, n do
    redis.call('HINCRBY', tot, ARGV[a], ARGV[a + 1])
    a = a + 2
  end
  n = tonumber(ARGV[a])
  a = a + 1
  for i = 1, n do
    redis.call('HINCRBYFLOAT', tot, ARGV[a], ARGV[a + 1])
    a = a + 2
  end
  for k = 3, #KEYS do
    n = tonumber(ARGV[a])
    a = a + 1
    -- in chunks: unpack() of thousands of values overflows Lua's C stack
    for i = a, a + n - 1, 1000 do
      redis.call('RPUSH', KEYS[k], unpack(ARGV, i, math.min(i + 999, a + n - 1)))
    end
    a = a + n
    redis.call('LTRIM', KEYS[k], -window, -1)
    redis.call('PEXPIRE', KEYS[k], ttl)
  end
  if redis.call('EXISTS', tot) == 1 then redis.call('PEXPIRE', tot, ttl) end
end
redis.call('HSET', rep, replica, now_ms .. ' ' .. last .. ' ' .. ARGV[5])
redis.call('PEXPIRE', rep, ttl)
return 1
"""

READ_LUA = """
-- KEYS: the totals hash, the replicas hash, then the latency lists to read.
-- ARGV: pending_ttl_ms, ttl_ms. Returns the totals, the lists, and the pending counts of
-- the replicas that published within pending_ttl_ms; forgets replicas silent past ttl_ms.
local clock = redis.call('TIME')
local now_ms = tonumber(clock[1]) * 1000 + math.floor(tonumber(clock[2]) / 1000)
local pending_ttl, ttl = tonumber(ARGV[1]), tonumber(ARGV[2])
local pending = {}
local entries = redis.call('HGETALL', KEYS[2])
for i = 1, #entries, 2 do
  local written, counts = string.match(entries[i + 1], '^(%d+) %-?%d+ (.*)$')
  local age = now_ms - tonumber(written)
  if age > ttl then
    redis.call('HDEL', KEYS[2], entries[i])
  elseif age <= pending_ttl then
    pending[#pending + 1] = counts
  end
end
local lists = {}
for k = 3, #KEYS do lists[#lists + 1] = redis.call('LRANGE', KEYS[k], 0, -1) end
return {redis.call('HGETALL', KEYS[1]), lists, pending}
"""


class RedisScoreBoard:
    """The fleet's scoreboard in Redis (or a Redis Cluster): one ``EVALSHA`` per publication
    and per read, each on one tenant's keys (one slot)."""

    kind = "redis"

    def __init__(
        self,
        url: str,
        timeout_s: float,
        retry_s: float,
        cluster: bool = False,
        prefix: str = "pop",
        pending_ttl_s: float = PENDING_TTL_S,
        ttl_s: float = SHARED_TTL_S,
    ) -> None:
        self.prefix = prefix
        self.pending_ttl_s = pending_ttl_s
        self.ttl_s = ttl_s
        self._redis = RedisScripts(url, timeout_s, retry_s, cluster, ScoreBoardUnavailable)
        self._publish = self._redis.script(PUBLISH_LUA)
        self._read = self._redis.script(READ_LUA)

    def keys(self, tenant: str) -> tuple[str, str, str]:
        """(totals key, replicas key, latency list prefix) of a tenant."""
        base = f"{self.prefix}:ab:{{ab:{quote(tenant, safe='')}}}"
        return f"{base}:tot", f"{base}:rep", f"{base}:lat:"

    async def publish(
        self,
        replica: str,
        seq: int,
        tenant: str,
        deltas: Mapping[str, Tally],
        pending: Mapping[str, int],
    ) -> None:
        tot, rep, lat = self.keys(tenant)
        keys = [tot, rep]
        ints: list[str | int] = []
        floats: list[str] = []
        lists: list[str | int] = []
        for model, delta in deltas.items():
            m = quote(model, safe="")
            for name in COUNTS:
                if value := getattr(delta, name):
                    ints += [f"{m}:{name}", value]
            for name in SCORES:
                if delta.sums[name]:
                    floats += [f"{m}:{name}", repr(float(delta.sums[name]))]
            if delta.latencies:
                keys.append(lat + m)
                # repr of a float round-trips exactly (and a numpy scalar's would not parse)
                lists += [len(delta.latencies), *(repr(float(v)) for v in delta.latencies)]
        args = [
            replica,
            seq,
            _ms(self.ttl_s),
            LATENCY_WINDOW,
            _encode_counts(pending),
            len(ints) // 2,
            *ints,
            len(floats) // 2,
            *floats,
            *lists,
        ]
        await self._redis.call(self._publish, keys, args, tenant)

    async def read(
        self, tenant: str, models: Sequence[str]
    ) -> tuple[dict[str, Tally], dict[str, int]]:
        tot, rep, lat = self.keys(tenant)
        models = list(models)
        keys = [tot, rep] + [lat + quote(m, safe="") for m in models]
        flat, lists, entries = await self._redis.call(
            self._read, keys, [_ms(self.pending_ttl_s), _ms(self.ttl_s)], tenant
        )
        totals: dict[str, Tally] = {}
        for i in range(0, len(flat), 2):
            model, _, name = flat[i].rpartition(":")
            tally = totals.setdefault(unquote(model), Tally())
            if name in SCORES:
                tally.sums[name] = float(flat[i + 1])
            elif name in COUNTS:
                setattr(tally, name, int(flat[i + 1]))
        for model, values in zip(models, lists, strict=True):
            if values:
                totals.setdefault(model, Tally()).latencies.extend(map(float, values))
        pending: dict[str, int] = {}
        for entry in entries:
            for model, n in _decode_counts(entry).items():
                pending[model] = pending.get(model, 0) + n
        return totals, pending

    async def close(self) -> None:
        await self._redis.close()


def _ms(seconds: float) -> int:
    return max(1, round(seconds * 1000))


def _encode_counts(counts: Mapping[str, int]) -> str:
    return ",".join(f"{quote(m, safe='')}={n}" for m, n in sorted(counts.items()))


def _decode_counts(raw: str) -> dict[str, int]:
    out = {}
    for part in filter(None, raw.split(",")):
        model, _, n = part.partition("=")
        out[unquote(model)] = int(n)
    return out
