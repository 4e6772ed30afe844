"""One behaviour suite for both track stores (memory and a real Redis), plus what only
Redis has: the key layout, one round trip per request, and failing fast when it is down."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from pop.service.request.resample import HISTORY_S
from pop.service.state.tracks import (
    MEMBER_CHARS,
    NO_CUTOFF,
    MemoryTrackStore,
    RedisTrackStore,
    TrackStore,
    TrackStoreUnavailable,
    TrackUpdate,
    decode_points,
    track_bytes,
)
from tests.helpers.processes import free_port

GAP = 0.5


def pts(*ts: float, x0: float = 0.0) -> np.ndarray:
    t = np.asarray(ts, np.float64)
    nan = np.full_like(t, np.nan)
    return np.stack([t, x0 + 10 * t, 2 * t, nan, nan, nan], axis=1)


def dense(n: int) -> np.ndarray:
    """``n`` points 50 ms apart: all within the track window."""
    return pts(*(0.05 * k for k in range(n)))


def up(agent: str, points: np.ndarray, kind: int = 0) -> TrackUpdate:
    return TrackUpdate(agent, kind, points)


Run = Callable[..., object]


@pytest.fixture(params=["memory", "redis"])
def run(request: pytest.FixtureRequest) -> Run:
    """``run(scenario, **store_options)``: awaits ``scenario(store)`` with a fresh store."""
    redis_url = None
    if request.param == "redis":
        server = request.getfixturevalue("redis_server")
        server.client().flushall()
        redis_url = server.url

    def make(ttl_s: float = 30.0, max_points: int = 1000, max_bytes: int = 1 << 30) -> TrackStore:
        """``max_bytes``: the memory store's bound, or Redis's budget of a tenant."""
        if redis_url is None:
            return MemoryTrackStore(ttl_s, GAP, max_points, max_bytes)
        return RedisTrackStore(
            redis_url, ttl_s, GAP, max_points, timeout_s=1.0, retry_s=0.5,
            tenant_max_bytes=max_bytes,
        )  # fmt: skip

    def go(scenario: Callable[[TrackStore], Awaitable[object]], **options: float) -> object:
        async def main() -> object:
            store = make(**options)
            try:
                return await scenario(store)
            finally:
                await store.close()

        return asyncio.run(main())

    return go


def times(store_result, agent: str) -> list[float]:
    return np.round(store_result.tracks[agent].points[:, 0], 6).tolist()


def test_points_merge_in_time_order_and_replays_change_nothing(run: Run) -> None:
    async def scenario(store: TrackStore) -> None:
        first = await store.merge("t", "s", [up("a", pts(0.2, 0.4))], NO_CUTOFF)
        assert not first.held_before and times(first, "a") == [0.2, 0.4]
        late = await store.merge("t", "s", [up("a", pts(0.1, 0.3, 0.5))], NO_CUTOFF)
        assert late.held_before and times(late, "a") == [0.1, 0.2, 0.3, 0.4, 0.5]
        before = (await store.session("t", "s"))["a"].points
        for _ in range(3):  # a retried request, and one that differs only within 1 ms
            await store.merge("t", "s", [up("a", pts(0.1, 0.3, 0.5))], NO_CUTOFF)
            await store.merge("t", "s", [up("a", pts(0.3004, x0=99.0))], NO_CUTOFF)
        after = (await store.session("t", "s"))["a"].points
        np.testing.assert_array_equal(after, before)
        # the values come back exactly as sent, missing fields included
        np.testing.assert_array_equal(after, pts(0.1, 0.2, 0.3, 0.4, 0.5))

    run(scenario)


def test_history_is_capped_at_the_window_and_the_point_limit(run: Run) -> None:
    async def window(store: TrackStore) -> None:
        t = np.round(np.arange(0.0, 12.0, 0.1), 6)
        kept = (await store.merge("t", "s", [up("a", pts(*t))], NO_CUTOFF)).tracks["a"].points
        assert kept[-1, 0] == t[-1] and kept[0, 0] >= t[-1] - HISTORY_S - GAP - 1e-9
        assert len(kept) == 55  # 5.4 s of 10 Hz points, the newest included

    async def cap(store: TrackStore) -> None:
        t = np.round(np.arange(0.0, 3.0, 0.1), 6)
        await store.merge("t", "cap", [up("a", pts(*t[:15]))], NO_CUTOFF)
        merged = await store.merge("t", "cap", [up("a", pts(*t[15:]))], NO_CUTOFF)
        assert times(merged, "a") == np.round(t[-20:], 6).tolist()

    run(window)
    run(cap, max_points=20)


def test_idle_tracks_expire_and_each_request_slides_the_ttl(run: Run) -> None:
    async def scenario(store: TrackStore) -> None:
        await store.merge("t", "s", [up("a", pts(0.0)), up("b", pts(0.0))], NO_CUTOFF)
        for _ in range(3):  # naming "a" (even without points) keeps it alive
            await asyncio.sleep(0.3)
            kept = await store.merge("t", "s", [up("a", pts())], NO_CUTOFF)
            assert kept.held_before and times(kept, "a") == [0.0]
        assert set(await store.session("t", "s")) == {"a"}  # "b" idled past the TTL
        await asyncio.sleep(0.75)
        assert await store.session("t", "s") == {}
        gone = await store.merge("t", "s", [up("a", pts())], NO_CUTOFF)
        assert not gone.held_before and len(gone.tracks["a"].points) == 0

    run(scenario, ttl_s=0.6)


def test_reading_a_session_does_not_refresh_it(run: Run) -> None:
    async def scenario(store: TrackStore) -> None:
        await store.merge("t", "s", [up("a", pts(0.0))], NO_CUTOFF)
        for _ in range(4):
            await asyncio.sleep(0.2)
            await store.session("t", "s")
        assert await store.session("t", "s") == {}

    run(scenario, ttl_s=0.6)


def test_other_live_agents_of_the_session_come_back_as_context(run: Run) -> None:
    async def scenario(store: TrackStore) -> None:
        await store.merge("t", "s", [up("old", pts(0.5), 1), up("recent", pts(0.9), 3)], NO_CUTOFF)
        merged = await store.merge("t", "s", [up("new", pts(1.0))], context_since=0.8)
        assert list(merged.tracks) == ["new", "recent"]
        assert merged.tracks["recent"].object_type == 3 and merged.held_before
        everything = await store.merge("t", "s", [up("new", pts())], NO_CUTOFF)
        assert set(everything.tracks) == {"new", "recent", "old"}
        assert everything.tracks["old"].object_type == 1
        retyped = await store.merge("t", "s", [up("old", pts(), 4)], NO_CUTOFF)
        assert retyped.tracks["old"].object_type == 4

    run(scenario)


def test_sessions_and_tenants_never_share_a_track(run: Run) -> None:
    async def scenario(store: TrackStore) -> None:
        await store.merge("t1", "s", [up("a", pts(1.0))], NO_CUTOFF)
        for tenant, session in [("t1", "s2"), ("t2", "s"), ("t1:s", ""), ("t", "1:s")]:
            other = await store.merge(tenant, session or "x", [up("a", pts())], NO_CUTOFF)
            assert not other.held_before and len(other.tracks["a"].points) == 0
        # ids that would forge each other's keys if they were pasted in raw
        await store.merge("t", "x}:y", [up("z", pts(1.0))], NO_CUTOFF)
        forged = await store.merge("t", "x", [up("y}:z", pts())], NO_CUTOFF)
        assert not forged.held_before and len(forged.tracks["y}:z"].points) == 0
        assert set(await store.session("t1", "s")) == {"a"}
        assert set(await store.session("t", "x}:y")) == {"z"}

    run(scenario)


def test_the_memory_store_evicts_the_least_recently_written_sessions_past_its_bytes() -> None:
    session = 3 * track_bytes(dense(10))  # three agents of ten points
    evicted: list[int] = []
    store = MemoryTrackStore(30.0, GAP, 1000, 3 * session, on_evict=lambda: evicted.append(1))

    async def write(name: str) -> None:
        await store.merge("t", name, [up(a, dense(10)) for a in "abc"], NO_CUTOFF)

    async def scenario() -> None:
        for name in ("s1", "s2", "s3"):
            await write(name)
        assert store.nbytes == 3 * session and not evicted
        await store.merge("t", "s1", [up("a", dense(1))], NO_CUTOFF)  # s1 is the newest now
        await write("s4")  # past the bytes: s2, the least recently written, goes
        assert len(evicted) == 1 and store.nbytes == 3 * session
        assert not await store.session("t", "s2")
        for kept in ("s1", "s3", "s4"):
            assert set(await store.session("t", kept)) == {"a", "b", "c"}

    asyncio.run(scenario())


# -- Redis only ------------------------------------------------------------------------------


def test_redis_layout_one_key_per_agent_in_the_sessions_slot(redis_server) -> None:
    from redis.crc import key_slot

    client = redis_server.client()
    client.flushall()

    async def scenario() -> RedisTrackStore:
        store = RedisTrackStore(redis_server.url, 30.0, GAP, 1000, 1.0, 0.5)
        await store.merge("acme", "car:17", [up("42", pts(0.1)), up("7", pts(0.1))], NO_CUTOFF)
        await store.close()
        return store

    store = asyncio.run(scenario())
    keys = sorted(client.keys("*"))
    assert keys == [
        "pop:idx:{acme:car%3A17}",
        "pop:trk:{acme:car%3A17}:42",
        "pop:trk:{acme:car%3A17}:7",
    ]
    assert len({key_slot(k.encode()) for k in keys}) == 1
    assert 29_000 < client.pttl(keys[1]) <= 30_000
    [(member, score)] = client.zrange(keys[1], 0, -1, withscores=True)
    assert score == 0.1 and len(member) == MEMBER_CHARS
    np.testing.assert_array_equal(decode_points(member), [[0.1, 1.0, 0.2] + [np.nan] * 3])
    assert store.keys("acme", "car:17")[0] == keys[0]


def test_redis_one_round_trip_per_request(redis_server) -> None:
    """Counted by the server itself: MONITOR lists every command a client sends (those a
    script runs are tagged "lua" and are not round trips)."""
    redis_server.client().flushall()

    async def scenario() -> None:
        store = RedisTrackStore(redis_server.url, 30.0, GAP, 1000, 1.0, 0.5)
        await store.merge("t", "s", [up("warm", pts(0.0))], NO_CUTOFF)  # connects, loads script
        await asyncio.sleep(0.3)
        print("--- measured ---", flush=True)
        client = redis_server.client()
        client.execute_command("ECHO", "start")
        for k in range(10):  # five agents per request, context read back as well
            updates = [up(f"a{i}", pts(0.1 * (k + 1))) for i in range(5)]
            await store.merge("t", "s", updates, NO_CUTOFF)
        client.execute_command("ECHO", "stop")
        await store.close()

    with redis_server.monitor() as lines:
        asyncio.run(scenario())
    start = next(i for i, line in enumerate(lines) if '"ECHO" "start"' in line)
    stop = next(i for i, line in enumerate(lines) if '"ECHO" "stop"' in line)
    sent = [line for line in lines[start + 1 : stop] if " lua] " not in line]
    assert len(sent) == 10 and all('"EVALSHA"' in line.upper() for line in sent), sent


def test_redis_down_fails_fast_then_backs_off() -> None:
    async def scenario() -> None:
        store = RedisTrackStore(f"redis://127.0.0.1:{free_port()}/0", 30.0, GAP, 1000, 0.25, 0.5)
        started = time.perf_counter()
        with pytest.raises(TrackStoreUnavailable) as down:
            await store.merge("t", "s", [up("a", pts(0.0))], NO_CUTOFF)
        assert down.value.reason == "connection"
        with pytest.raises(TrackStoreUnavailable) as waiting:
            await store.merge("t", "s", [up("a", pts(0.0))], NO_CUTOFF)
        assert waiting.value.reason == "backoff"
        assert time.perf_counter() - started < 0.5
        assert not await store.ping()
        await store.close()

    asyncio.run(scenario())


def test_redis_reads_the_earlier_text_members_too(redis_server) -> None:
    """A replica of the previous version wrote points as "t,x,y,heading,vx,vy" text; during
    a rolling upgrade both kinds sit in one track, and the merge reads them all, in order."""
    client = redis_server.client()
    client.flushall()
    store = RedisTrackStore(redis_server.url, 30.0, GAP, 1000, 1.0, 0.5)
    index, prefix = store.keys("acme", "mixed")
    client.zadd(prefix + "a", {"0.1,1.0,0.5,,,": 0.1, "0.2,2.0,0.5,0.25,3.0,0.0": 0.2})
    client.hset(index, "a", f"{int(time.time() * 1000)} 0")

    async def scenario() -> dict:
        merged = await store.merge("acme", "mixed", [up("a", pts(0.3))], NO_CUTOFF)
        await store.close()
        return merged.tracks

    track = asyncio.run(scenario())["a"].points
    assert track[:, 0].tolist() == [0.1, 0.2, 0.3]
    np.testing.assert_array_equal(
        track[:2, 1:], [[1.0, 0.5] + [np.nan] * 3, [2.0, 0.5, 0.25, 3.0, 0.0]]
    )


def test_redis_refuses_a_tenant_past_its_budget_and_no_other(redis_server) -> None:
    client = redis_server.client()
    client.flushall()
    budget = 64 * 100  # 100 points

    async def scenario() -> None:
        store = RedisTrackStore(redis_server.url, 0.5, GAP, 1000, 1.0, 5.0, tenant_max_bytes=budget)
        await store.merge("acme", "s", [up("a", dense(60))], NO_CUTOFF)
        with pytest.raises(TrackStoreUnavailable) as refused:  # 60 + 60 would pass 100
            await store.merge("acme", "other", [up("a", dense(60))], NO_CUTOFF)
        assert refused.value.reason == "budget" and "POP_REDIS_TENANT_MAX_BYTES" in str(
            refused.value
        )
        # nothing written, and no back-off: another tenant is served at once (retry_s is 5 s)
        assert not await store.session("acme", "other")
        merged = await store.merge("globex", "s", [up("a", dense(60))], NO_CUTOFF)
        assert len(merged.tracks["a"].points) == 60
        # replacing points within the session's own bytes is fine: a replay adds nothing
        await store.merge("acme", "s", [up("a", dense(30))], NO_CUTOFF)
        usage, _ = store.usage_keys("acme")
        assert int(client.hget(usage, "*")) == 64 * 60
        await asyncio.sleep(0.6)  # the sessions expire, and their bytes are free again
        await store.merge("acme", "other", [up("a", dense(90))], NO_CUTOFF)
        assert int(client.hget(usage, "*")) == 64 * 90
        await store.close()

    asyncio.run(scenario())
