"""One behaviour suite for both A/B scoreboards (in the process, and a real Redis): scorers
on one board report what one scorer serving all their sessions reports; plus what only
Redis has: the key layout, no round trip on the request path, and an outage."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from pop.service.ops.metrics import Metrics
from pop.service.request.ab import OnlineScorer
from pop.service.request.resample import complete_track
from pop.service.state.scoreboard import (
    LATENCY_WINDOW,
    MemoryScoreBoard,
    RedisScoreBoard,
    ScoreBoard,
    Tally,
)
from tests.helpers.processes import free_port, start_redis

GAP = 0.5
WEIGHTS = {"hivt": 0.5, "pop": 0.5}
VERSIONS = {"hivt": "h1", "pop": "p1"}

Boards = Callable[..., ScoreBoard]
Run = Callable[[Callable[[Boards], Awaitable[object]]], object]


@pytest.fixture(params=["memory", "redis"])
def run(request: pytest.FixtureRequest) -> Run:
    """``run(scenario)`` awaits ``scenario(boards)``; each ``boards()`` is a replica's view of
    one fresh board (memory: the same instance; Redis: a client of its own)."""
    if request.param == "memory":
        shared: dict[str, MemoryScoreBoard] = {}

        def boards(pending_ttl_s: float = 10.0) -> ScoreBoard:
            return shared.setdefault("board", MemoryScoreBoard(pending_ttl_s))

    else:
        server = request.getfixturevalue("redis_server")
        server.client().flushall()

        def boards(pending_ttl_s: float = 10.0) -> ScoreBoard:
            return RedisScoreBoard(server.url, 1.0, 0.5, pending_ttl_s=pending_ttl_s)

    def go(scenario: Callable[[Boards], Awaitable[object]]) -> object:
        return asyncio.run(scenario(boards))

    return go


def scorer(board: ScoreBoard | None = None) -> OnlineScorer:
    return OnlineScorer(Metrics(), 120.0, 100_000, GAP, board)


def drive(scorers: list[OnlineScorer], session: str, tenant: str = "acme", seed: int = 0):
    """A 4-agent session streamed for 90 frames, frame k served by scorers[k % n]."""
    rng = np.random.default_rng(seed)
    ids = [f"car-{a}" for a in range(4)]
    for k in range(90):
        s = scorers[k % len(scorers)]
        now = round(k * 0.1, 6)
        t = np.arange(max(0, k - 54), k + 1) * 0.1
        tracks = {}
        for a, agent_id in enumerate(ids):
            pts = np.full((len(t), 6), np.nan)
            pts[:, 0], pts[:, 1], pts[:, 2] = t, (5 + a) * t, a + 0.1 * np.sin(t)
            tracks[agent_id] = complete_track(pts, GAP)
        model = "pop" if seed % 2 else "hivt"
        s.observe(tenant, session, now, tracks)
        traj = (
            rng.normal(0, 1, (4, 6, 60, 2))
            + np.stack([tracks[a][-1, 1:3] for a in ids])[:, None, None]
        )
        s.record(tenant, session, model, now, ids, traj, rng.dirichlet(np.ones(6), 4))
        s.record_request(model, 0.002 + 0.001 * (k % 7), tenant)


def arms(report) -> dict[str, dict]:
    return {a.model: a.model_dump() for a in report.arms}


MEANS = ("mean_min_ade", "mean_min_fde", "mean_top_ade", "mean_top_fde")


def without_means(arms: dict[str, dict]) -> dict[str, dict]:
    return {m: {k: v for k, v in arm.items() if k not in MEANS} for m, arm in arms.items()}


def test_a_report_covers_every_scorer_on_the_board(run: Run) -> None:
    """Two scorers, each serving its own sessions, report what one scorer serving all of
    them reports: requests, scores, pending, latencies."""

    async def scenario(boards: Boards) -> None:
        a, b, alone = scorer(boards()), scorer(boards()), scorer()
        for seed, s in enumerate([a, b, a, b]):
            drive([s], f"s{seed}", seed=seed)
            drive([alone], f"s{seed}", seed=seed)
        assert await a.flush() and await b.flush()
        want = arms(await alone.report(WEIGHTS, VERSIONS, "acme"))
        for s in (a, b):
            report = await s.report(WEIGHTS, VERSIONS, "acme")
            assert report.scope == ("local" if boards().kind == "memory" else "shared")
            got = arms(report)
            assert got.keys() == want.keys() == {"hivt", "pop"}
            for model in want:
                for name in MEANS:  # sums added in another order
                    assert got[model][name] == pytest.approx(want[model][name], rel=1e-12)
            assert without_means(got) == without_means(want)
        assert want["pop"]["requests"] == 180 and want["pop"]["scored_predictions"] == 2 * 30 * 4
        assert want["pop"]["pending_predictions"] == 2 * 60 * 4
        await a.close()
        await b.close()

    run(scenario)


def test_tenants_never_share_a_tally(run: Run) -> None:
    async def scenario(boards: Boards) -> None:
        a, b = scorer(boards()), scorer(boards())
        drive([a, b], "same", tenant="acme:eu/1")
        drive([b], "same", tenant="acme")
        assert await a.flush() and await b.flush()
        for s in (a, b):
            eu = arms(await s.report(WEIGHTS, VERSIONS, "acme:eu/1"))
            plain = arms(await s.report(WEIGHTS, VERSIONS, "acme"))
            other = arms(await s.report(WEIGHTS, VERSIONS, "nobody"))
            assert eu["hivt"]["requests"] == plain["hivt"]["requests"] == 90
            assert other["hivt"]["requests"] == 0 and other["hivt"]["pending_predictions"] == 0
        await a.close()
        await b.close()

    run(scenario)


def test_the_pending_count_of_a_silent_replica_stops_counting(run: Run) -> None:
    """A replica that stops publishing (it died) holds predictions nobody will score: its
    pending count is summed only while fresh; its finished tallies stay."""

    async def scenario(boards: Boards) -> None:
        alive, dying = scorer(boards(0.5)), scorer(boards(0.5))
        drive([alive], "s1")
        drive([dying], "s2")
        assert await dying.flush()
        both = arms(await alive.report(WEIGHTS, VERSIONS, "acme"))["hivt"]
        assert both["pending_predictions"] == 2 * 240 and both["requests"] == 180
        await asyncio.sleep(0.7)  # past the pending TTL; "alive" republishes on report
        later = arms(await alive.report(WEIGHTS, VERSIONS, "acme"))["hivt"]
        assert later["pending_predictions"] == 240 and later["requests"] == 180
        assert later["scored_predictions"] == both["scored_predictions"]
        await alive.close()

    run(scenario)


def test_a_repeated_publication_is_applied_once(run: Run) -> None:
    """A publication whose call timed out may have run: it is sent again with the same
    sequence number, and the board adds it once."""

    async def scenario(boards: Boards) -> None:
        board = boards()
        delta = Tally(requests=3, scored=2, sums={n: 1.5 for n in Tally().sums})
        delta.latencies.extend([0.01, 0.02, 0.03])
        for _ in range(3):
            await board.publish("r1", 7, "acme", {"pop": delta}, {"pop": 5})
        await board.publish("r1", 6, "acme", {"pop": delta}, {"pop": 4})  # older: ignored
        totals, pending = await board.read("acme", ["hivt", "pop"])
        assert (totals["pop"].requests, totals["pop"].scored) == (3, 2)
        assert totals["pop"].sums["min_ade"] == 1.5 and list(totals["pop"].latencies) == [
            0.01,
            0.02,
            0.03,
        ]
        assert pending == {"pop": 4}  # the pending count is the newest, applied or not
        await board.publish("r1", 8, "acme", {"pop": delta}, {})
        totals, pending = await board.read("acme", ["hivt", "pop"])
        assert totals["pop"].requests == 6 and pending == {}
        await board.close()

    run(scenario)


def test_latencies_are_a_window_of_the_newest(run: Run) -> None:
    async def scenario(boards: Boards) -> None:
        a, b = scorer(boards()), scorer(boards())
        for k in range(LATENCY_WINDOW):
            a.record_request("pop", 1.0 + k, "acme")
        assert await a.flush()
        for _ in range(100):
            b.record_request("pop", 0.001, "acme")
        [arm] = [x for x in (await b.report({"pop": 1.0}, {}, "acme")).arms]
        assert arm.requests == LATENCY_WINDOW + 100
        # the oldest 100 of a's fell out: the median is that of a's newest 9,900 and b's 100
        newest = np.concatenate([1.0 + np.arange(100, LATENCY_WINDOW), np.full(100, 0.001)])
        assert arm.latency_ms.p50 == pytest.approx(np.percentile(newest, 50) * 1000)
        await a.close()
        await b.close()

    run(scenario)


# -- Redis only ------------------------------------------------------------------------------


def test_redis_layout_every_call_in_the_tenants_slot_and_expiring(redis_server) -> None:
    from redis.crc import key_slot

    client = redis_server.client()
    client.flushall()

    async def scenario() -> RedisScoreBoard:
        board = RedisScoreBoard(redis_server.url, 1.0, 0.5)
        s = scorer(board)
        drive([s], "car:17", tenant="acme:{eu}")
        await s.close()
        return board

    board = asyncio.run(scenario())
    keys = sorted(client.keys("*"))
    tot, rep, lat = board.keys("acme:{eu}")
    assert keys == [f"{lat}hivt", rep, tot]
    assert tot == "pop:ab:{ab:acme%3A%7Beu%7D}:tot"  # no id can forge a ':', '{' or '}'
    assert len({key_slot(k.encode()) for k in keys}) == 1
    assert all(0 < client.pttl(k) <= 7 * 24 * 3600 * 1000 for k in keys)
    assert client.hget(tot, "hivt:requests") == "90"
    assert client.llen(f"{lat}hivt") == 90
    [entry] = client.hgetall(rep).values()
    assert entry.split(" ", 2)[2] == ""  # closed: its pending predictions are gone with it


def test_no_redis_call_on_the_request_path(redis_server) -> None:
    """Counted by the server (MONITOR): recording, observing and counting requests send
    nothing; a flush sends one EVALSHA per tenant with something to publish."""
    redis_server.client().flushall()

    async def scenario() -> None:
        s = scorer(RedisScoreBoard(redis_server.url, 1.0, 0.5))
        s.record_request("pop", 0.01, "warm")
        assert await s.flush()  # connects and loads the script
        await asyncio.sleep(0.3)
        client = redis_server.client()
        client.execute_command("ECHO", "start")
        drive([s], "s1", tenant="t1")
        drive([s], "s2", tenant="t2", seed=1)
        client.execute_command("ECHO", "requests done")
        published = s.metrics.registry.get_sample_value
        before = published("pop_ab_publications_total", {"outcome": "ok"})
        assert await s.flush()
        # what the metric counts is what a benchmark subtracts from Redis's own count
        assert published("pop_ab_publications_total", {"outcome": "ok"}) == before + 2
        client.execute_command("ECHO", "stop")
        await s.board.close()

    with redis_server.monitor() as lines:
        asyncio.run(scenario())
    start = next(i for i, line in enumerate(lines) if '"ECHO" "start"' in line)
    done = next(i for i, line in enumerate(lines) if '"ECHO" "requests done"' in line)
    stop = next(i for i, line in enumerate(lines) if '"ECHO" "stop"' in line)
    assert lines[start + 1 : done] == []
    sent = [line for line in lines[done + 1 : stop] if " lua] " not in line]
    # a second connection's handshake is no data round trip: the tenants publish concurrently
    calls = [line for line in sent if '"HELLO"' not in line and '"CLIENT"' not in line]
    # t1 and t2; "warm" has nothing new to publish (its pending count is unchanged)
    assert len(calls) == 2 and all('"EVALSHA"' in line.upper() for line in calls), [
        line[:160] for line in calls
    ]


def test_redis_down_the_report_is_local_and_nothing_is_lost() -> None:
    """Requests never wait for the scoreboard; while it is down the report is this
    replica's own (scope "unavailable"), and its tallies are published once it is back."""
    redis = start_redis()
    try:

        async def scenario() -> None:
            a = scorer(RedisScoreBoard(redis.url, 0.25, 0.2))
            b = scorer(RedisScoreBoard(redis.url, 0.25, 0.2))
            drive([b], "b")
            assert await b.flush()
            redis.stop()
            drive([a], "a")  # nothing on this path touches Redis
            down = await a.report(WEIGHTS, VERSIONS, "acme")
            assert down.scope == "unavailable"
            assert arms(down)["hivt"]["requests"] == 90  # a's own only
            assert arms(down)["hivt"]["pending_predictions"] == 240
            redis.start()  # empty: b's published tallies are gone, a's are still to come
            await asyncio.sleep(0.3)  # past the back-off
            back = await a.report(WEIGHTS, VERSIONS, "acme")
            assert back.scope == "shared"
            assert arms(back)["hivt"]["requests"] == 90
            assert arms(back)["hivt"]["scored_predictions"] == 30 * 4
            await a.close()
            await b.close()

        asyncio.run(scenario())
    finally:
        redis.stop()


def test_a_scoreboard_that_never_answers_fails_fast() -> None:
    async def scenario() -> None:
        s = scorer(RedisScoreBoard(f"redis://127.0.0.1:{free_port()}/0", 0.25, 0.5))
        drive([s], "s")
        report = await s.report(WEIGHTS, VERSIONS, "acme")
        again = await s.report(WEIGHTS, VERSIONS, "acme")  # backing off
        assert report.scope == again.scope == "unavailable"
        assert arms(again)["hivt"]["requests"] == 90
        await s.board.close()

    asyncio.run(scenario())
