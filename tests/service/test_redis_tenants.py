"""One tenant's load on the shared Redis never reaches another tenant's cache (issue 31,
finding 2): a big session request is split into merge calls of bounded size, and the
back-off after a failed call is the failing tenant's alone. Against a real ``pop serve`` and
a real ``redis-server``; the figures (script time per request size, the flood at 15 s) are
``bench/cache_script.py``'s, never asserted here."""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from collections.abc import Iterator

import httpx
import pytest

from pop.service.state.tracks import (
    CALL_MEMBERS,
    CALL_POINTS,
    NO_CUTOFF,
    RedisTrackStore,
    TrackStoreUnavailable,
    TrackUpdate,
)
from tests.helpers.paths import REPO
from tests.helpers.processes import ServeProcess

sys.path.insert(0, str(REPO / "bench"))
from cache_script import TENANT_HEADER, big_body, flood, updates  # noqa: E402

FLOOD_S = 3.0


@pytest.fixture(scope="module")
def served(redis_server, tmp_path_factory) -> Iterator[ServeProcess]:
    """``pop serve`` on that Redis, default POP_REDIS_TIMEOUT_S (0.25 s) and RETRY_S (1 s)."""
    env = {"REDIS_URL": redis_server.url, "POP_TENANT_HEADER": TENANT_HEADER}
    log = tmp_path_factory.mktemp("redis-tenants") / "serve.log"
    with ServeProcess(log, env) as server:
        server.wait_ready()
        yield server
        assert "Traceback" not in server.log(), server.log()


def test_big_session_requests_of_one_tenant_cost_another_no_frame_and_no_point(
    redis_server, served
) -> None:
    """Tenant ``big`` keeps two 1,024-agent x 50-point session requests in flight (each
    5 s of new points) while tenant ``small`` streams one frame of two agents at a time.
    Before: each big request was one script of 0.7-1.5 s, past POP_REDIS_TIMEOUT_S, and the
    back-off that followed was global: most of ``small``'s frames were ``unavailable`` and
    their points never stored. (The big requests' own answers are the next test's: here
    they share two cores with everything else, and their statuses are only printed.)"""
    redis_server.client().flushall()
    result = flood(served.url, redis_server, FLOOD_S)
    print(result)
    assert not result.errors, result.errors
    assert sum(result.big.values()) >= 2
    frames = sum(result.small.values())
    assert frames >= 5 and result.small.get("unavailable", 0) == 0, result.small
    assert result.small_points_held == result.small_points_sent, result


def test_a_big_session_request_is_answered_from_the_cache_it_wrote(redis_server, served) -> None:
    """One 1,024 x 50-point session request: split into merge calls of CALL_POINTS, each
    far inside the timeout, so its answer is a ``miss`` of the cache it wrote, not an
    ``unavailable`` beside 51,200 written points (before: one script of 0.7-1.5 s)."""
    client = redis_server.client()
    client.flushall()
    before = client.info("commandstats").get("cmdstat_evalsha", {}).get("calls", 0)
    r = httpx.post(f"{served.url}/v1/predict", content=big_body("alone", 0), timeout=60,
                   headers={TENANT_HEADER: "big", "content-type": "application/json"})  # fmt: skip
    assert r.status_code == 200 and r.json()["cache"] == "miss", r.text[:300]
    calls = client.info("commandstats")["cmdstat_evalsha"]["calls"] - before
    assert calls >= -(-1024 * 50 // CALL_POINTS)  # (and the A/B board's publications)
    held = [client.zcard(k) for k in client.keys("pop:trk:{big:alone}:*")]
    assert len(held) == 1024 and set(held) == {50}


def test_a_large_merge_is_split_and_merges_as_one_call_would(redis_server) -> None:
    """A request past CALL_POINTS is several calls; what comes back and what Redis holds are
    what one call gives: every named agent's track, the session's other agents as context
    (not the named ones of an earlier call), the budget checked for the whole request."""
    redis_server.client().flushall()
    agents = 2 * CALL_POINTS // 50 + 10  # three calls of 50-point agents

    async def scenario() -> None:
        store = RedisTrackStore(redis_server.url, 30.0, 0.5, 1000, 5.0, 1.0)
        await store.merge("t", "s", [TrackUpdate("other", 2, updates(1, 3, 0.0)[0].points)],
                          NO_CUTOFF)  # fmt: skip
        sent = updates(agents, 50, 0.0)
        merged = await store.merge("t", "s", sent, NO_CUTOFF)
        assert merged.held_before
        assert list(merged.tracks) == [u.agent_id for u in sent] + ["other"]
        for u in sent:
            assert (merged.tracks[u.agent_id].points == u.points).all()
        assert merged.tracks["other"].object_type == 2
        held = await store.session("t", "s")
        assert len(held) == agents + 1 and all(len(held[u.agent_id].points) == 50 for u in sent)
        # the budget is the whole request's: its first call alone would fit, all of it not
        points = agents * 50
        tight = RedisTrackStore(redis_server.url, 30.0, 0.5, 1000, 5.0, 1.0,
                                tenant_max_bytes=64 * (points - 1))  # fmt: skip
        with pytest.raises(TrackStoreUnavailable) as refused:
            await tight.merge("u", "s", updates(agents, 50, 0.0), NO_CUTOFF)
        assert refused.value.reason == "budget" and not await tight.session("u", "s")
        fits = await tight.merge("u", "s", updates(agents - 1, 50, 0.0), NO_CUTOFF)
        assert len(fits.tracks) == agents - 1 and not fits.held_before
        usage, _ = tight.usage_keys("u")
        assert int(redis_server.client().hget(usage, "*")) == 64 * (points - 50)
        # tracks already long: a call stops once it has read CALL_MEMBERS members, and the
        # next goes on from the agent after (40 agents of 1,000 points: 3 calls, not 1)
        await store.merge("t", "long", updates(40, 1000, -2.0, 0.002), NO_CUTOFF)
        evalsha = redis_server.client().info("commandstats")["cmdstat_evalsha"]["calls"]
        more = await store.merge("t", "long", updates(40, 1, 0.0), NO_CUTOFF)
        calls = redis_server.client().info("commandstats")["cmdstat_evalsha"]["calls"] - evalsha
        assert calls == -(-40 * 1000 // CALL_MEMBERS)
        assert list(more.tracks) == [f"a{i}" for i in range(40)]
        assert all(len(t.points) == 1000 and t.points[-1, 0] == 0.0 for t in more.tracks.values())
        for s in (store, tight):
            await s.close()

    asyncio.run(scenario())


def test_a_tenant_whose_call_timed_out_backs_off_alone(redis_server) -> None:
    """Redis held busy (a script of another client) past one tenant's call timeout: that
    tenant backs off for POP_REDIS_RETRY_S, and another tenant's next call is served."""
    client = redis_server.client()
    client.flushall()
    busy = threading.Thread(
        target=client.eval,
        args=("local function now() local c = redis.call('TIME') return c[1] + c[2] / 1e6 end "
              "local t = now() + 0.6 while now() < t do end", 0),
    )  # fmt: skip

    async def scenario() -> None:
        store = RedisTrackStore(redis_server.url, 30.0, 0.5, 1000, 0.2, 30.0)
        point = updates(1, 1, 0.0)
        await store.merge("warm", "s", point, NO_CUTOFF)  # connected, script loaded
        busy.start()
        await asyncio.sleep(0.1)
        with pytest.raises(TrackStoreUnavailable) as slow:
            await store.merge("acme", "s", point, NO_CUTOFF)
        assert slow.value.reason == "timeout"
        while busy.is_alive():
            await asyncio.sleep(0.05)
        # globex's call goes through; acme's are turned away until its retry_s (30 s) passes
        assert len((await store.merge("globex", "s", point, NO_CUTOFF)).tracks["a0"].points)
        with pytest.raises(TrackStoreUnavailable) as waiting:
            await store.merge("acme", "s", point, NO_CUTOFF)
        assert waiting.value.reason == "backoff"
        await store.close()

    started = time.monotonic()
    asyncio.run(scenario())
    busy.join(5)
    assert time.monotonic() - started < 10
