"""Scale-out: replicas share a session's tracks and the A/B report through one Redis, the
Redis key layout is cluster-safe (every key of one call hashes to one slot), and with
``POP_REDIS_CLUSTER`` real servers run on a real Redis Cluster.

Two replicas here are two LiveServers in this process over the shared models (separate app
state: their own A/B scorer, map registry, inference worker); a session's frames alternate
between them. What replicas do *not* share is measured too: registered maps are per replica
(pop/service/state/maps.py), and pending predictions stay in the replica that made them
(pop/service/request/ab.py).
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time

import numpy as np
import pytest

from tests.helpers.processes import ServeProcess, serve, wait_until
from tests.helpers.scenes import av2_agents, av2_map

STEPS = 80  # frames streamed; predictions made up to step STEPS - 61 get scored
SESSION = "scale-out-1"


def stream(servers, scene, full: set[str]) -> tuple[list[dict], list[dict]]:
    """Stream the scene frame by frame, frame k to servers[k % len(servers)]."""
    responses = []
    for step in range(STEPS):
        server = servers[step % len(servers)]
        body = {
            "model": "ab",
            "session_id": SESSION,
            "map_id": "av2",
            "agents": av2_agents(scene, range(step, step + 1), full),
        }
        responses.append(server.predict(body))
    return responses, settled_reports(servers, STEPS)


def settled_reports(servers, requests: int) -> list[dict]:
    """Every replica's report once each shows ``requests`` requests: a replica publishes its
    tallies every second, so another replica's report sees them within about that."""
    reports: list[dict] = []

    def settled() -> bool:
        reports[:] = [s.http.get("/v1/ab/report").json() for s in servers]
        return all(sum(a["requests"] for a in r["arms"]) == requests for r in reports)

    assert wait_until(settled, 15), reports
    return reports


def arm_of(report: dict, model: str) -> dict:
    return next(a for a in report["arms"] if a["model"] == model)


@pytest.fixture(scope="module")
def runs(registry, redis_server, av2_scene):
    """The same session once on one replica (Redis db 1), once alternating over two (db 2)."""
    scene = av2_scene
    full = {scene.agents.ids[i] for i in np.flatnonzero(scene.agents.valid.all(axis=1))}
    base = f"redis://127.0.0.1:{redis_server.port}"
    out = {}
    with serve(registry, redis_url=f"{base}/1") as one:
        assert one.http.put("/v1/maps/av2", json=av2_map(scene)).status_code == 201
        out["one"] = stream([one], scene, full)
    with (
        serve(registry, redis_url=f"{base}/2") as a,
        serve(registry, redis_url=f"{base}/2") as b,
    ):
        # maps are per replica: registered on one, unknown to the other until registered there
        assert a.http.put("/v1/maps/av2", json=av2_map(scene)).status_code == 201
        out["map_on_other_before"] = b.http.get("/v1/maps/av2").status_code
        assert b.http.put("/v1/maps/av2", json=av2_map(scene)).status_code == 201
        out["two"] = stream([a, b], scene, full)
    return out


def test_alternating_replicas_give_the_predictions_of_one(runs) -> None:
    one, _ = runs["one"]
    two, _ = runs["two"]
    assert len(one) == len(two) == STEPS
    arms = {r["model"] for r in one}
    assert len(arms) == 1  # sticky: the session's arm
    for k, (r1, r2) in enumerate(zip(one, two, strict=True)):
        assert r2["model"] == r1["model"], f"frame {k}: another A/B arm"
        assert r2["cache"] == r1["cache"], f"frame {k}"
        assert [p["agent_id"] for p in r2["predictions"]] == [
            p["agent_id"] for p in r1["predictions"]
        ]
        for p1, p2 in zip(r1["predictions"], r2["predictions"], strict=True):
            t1 = np.array([m["trajectory"] for m in p1["modes"]])
            t2 = np.array([m["trajectory"] for m in p2["modes"]])
            np.testing.assert_allclose(t2, t1, atol=1e-4, err_msg=f"frame {k}")
    # the history grew across replicas: later frames predicted from the shared tracks
    assert one[-1]["cache"] == two[-1]["cache"]


def test_maps_are_per_replica(runs) -> None:
    assert runs["map_on_other_before"] == 404


def test_one_replicas_report_sees_the_predictions_of_both(runs) -> None:
    """Each replica's report covers both: every request, and the predictions both scored
    (each from the shared tracks) or still hold; the two reports are the same."""
    one, (report_one,) = runs["one"]
    _, reports = runs["two"]
    model = one[0]["model"]
    single = arm_of(report_one, model)
    assert report_one["scope"] == "shared"
    for report in reports:
        assert report["scope"] == "shared"
        arm = arm_of(report, model)
        assert arm["requests"] == single["requests"] == STEPS
        assert (
            arm["scored_predictions"] + arm["pending_predictions"]
            == single["scored_predictions"] + single["pending_predictions"]
        )
        # a replica scores a prediction on its own later requests only: the one that served
        # the last frames leaves at most a frame's predictions more pending than one replica
        assert (
            0
            <= single["scored_predictions"] - arm["scored_predictions"]
            <= len(one[-1]["predictions"])
        )
        assert arm["mean_min_ade"] == pytest.approx(single["mean_min_ade"], rel=0.05)
    first, second = ({a["model"]: a for a in r["arms"]} for r in reports)
    assert first == second


# -- Redis Cluster ------------------------------------------------------------------------


def _cluster_port() -> int:
    """A free port whose cluster bus port (+10000) is free too; Redis needs both <= 65535."""
    import random

    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20_000, 45_000)
        try:
            with socket.socket() as s1, socket.socket() as s2:
                s1.bind(("127.0.0.1", port))
                s2.bind(("127.0.0.1", port + 10_000))
        except OSError:
            continue
        return port
    raise RuntimeError("no free port pair for a cluster node")


def _wait_port(port: int) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"redis-server did not start on {port}")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Three masters, no replicas, on free loopback ports."""
    assert shutil.which("redis-server") and shutil.which("redis-cli")
    root = tmp_path_factory.mktemp("cluster")
    ports = [_cluster_port() for _ in range(3)]
    procs = []
    try:
        for port in ports:
            d = root / str(port)
            d.mkdir()
            procs.append(
                subprocess.Popen(
                    ["redis-server", "--port", str(port), "--bind", "127.0.0.1"]
                    + ["--cluster-enabled", "yes", "--cluster-config-file", "nodes.conf"]
                    + ["--save", "", "--appendonly", "no", "--dir", str(d)],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        for port in ports:
            _wait_port(port)
        subprocess.run(
            ["redis-cli", "--cluster", "create"]
            + [f"127.0.0.1:{p}" for p in ports]
            + ["--cluster-replicas", "0", "--cluster-yes"],
            check=True,
            capture_output=True,
            timeout=60,
        )
        import redis

        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            info = redis.Redis(port=ports[0], decode_responses=True).cluster("info")
            if info["cluster_state"] == "ok":
                break
            time.sleep(0.1)
        else:
            raise RuntimeError("cluster did not converge")
        yield ports
    finally:
        for p in procs:
            p.terminate()
            p.wait(10)


def _owner(ports: list[int], key: str) -> int:
    """The port of the master that serves ``key``'s slot."""
    import redis

    r = redis.Redis(port=ports[0], decode_responses=True)
    slot = r.cluster("keyslot", key)
    for start, end, master, *_ in r.execute_command("CLUSTER", "SLOTS"):
        if start <= slot <= end:
            return int(master[1])
    raise AssertionError(f"no node serves slot {slot}")


def _store(port: int, cluster: bool = False):
    from pop.service.state.tracks import RedisTrackStore

    return RedisTrackStore(
        f"redis://127.0.0.1:{port}/0",
        ttl_s=30,
        max_gap_s=0.5,
        max_points=1000,
        timeout_s=2.0,
        retry_s=0.01,
        cluster=cluster,
    )


async def _merge_on(
    port: int, tenant: str, session: str, agents: list[str], t: float, cluster: bool = False
):
    from pop.service.state.tracks import NO_CUTOFF, TrackUpdate

    store = _store(port, cluster)
    try:
        updates = [
            TrackUpdate(a, 0, np.array([[t, float(i), 0.0, 0.0, 1.0, 0.0]]))
            for i, a in enumerate(agents)
        ]
        return await store.merge(tenant, session, updates, NO_CUTOFF)
    finally:
        await store.close()


def test_every_key_of_a_request_is_in_one_cluster_slot(cluster) -> None:
    """The keys two merges wrote on the node that owns the session's slot (the node was
    empty before) all hash to that slot, and the script runs on a cluster node, context
    agents included (read through the index: undeclared in KEYS, but in the slot)."""
    import asyncio

    import redis

    tenant, session = "acme:eu/1", "drive {7}"  # ids with ':', '/', '{', '}' and a space
    index, prefix = _store(cluster[0]).keys(tenant, session)
    port = _owner(cluster, index)
    first = asyncio.run(_merge_on(port, tenant, session, ["car-1", "car-2"], 0.0))
    assert set(first.tracks) == {"car-1", "car-2"}
    # a later request names one agent: the other comes back as context
    second = asyncio.run(_merge_on(port, tenant, session, ["car-1"], 0.1))
    assert list(second.tracks) == ["car-1", "car-2"] and second.held_before
    node = redis.Redis(port=port, decode_responses=True)
    touched = sorted(node.scan_iter("pop:*"))
    assert index in touched and f"{prefix}car-1" in touched and f"{prefix}car-2" in touched
    slots = {node.cluster("keyslot", k) for k in touched}
    assert len(slots) == 1, dict(zip(touched, slots, strict=False))
    # the hash tag decides the slot: any suffix after it stays in the session's slot
    assert node.cluster("keyslot", f"{prefix}any-other-agent") in slots


def test_a_non_owner_node_redirects_and_the_store_degrades(cluster) -> None:
    """Without cluster mode the client is a plain Redis client: pointed at a node that does
    not own the session's slot, the merge gets MOVED and the request is answered without
    the cache (TrackStoreUnavailable), never wrongly."""
    import asyncio

    from pop.service.state.tracks import TrackStoreUnavailable

    tenant, session = "default", "moved"
    index, _ = _store(cluster[0]).keys(tenant, session)
    owner = _owner(cluster, index)
    other = next(p for p in cluster if p != owner)
    with pytest.raises(TrackStoreUnavailable) as e:
        asyncio.run(_merge_on(other, tenant, session, ["car-1"], 0.0))
    from redis.exceptions import MovedError

    assert e.value.reason == "error" and isinstance(e.value.__cause__, MovedError)


def _sessions_on_every_node(ports: list[int], tenant: str, prefix: str) -> dict[int, str]:
    """Per master, a session name whose slot it owns."""
    out: dict[int, str] = {}
    for k in range(1000):
        index, _ = _store(ports[0]).keys(tenant, f"{prefix}{k}")
        out.setdefault(_owner(ports, index), f"{prefix}{k}")
        if len(out) == len(ports):
            return out
    raise AssertionError("no session name for some node")


def test_a_cluster_client_follows_the_slots_from_any_node(cluster) -> None:
    """With cluster mode the same merge, sent through a node that owns none of the
    sessions, lands on each session's owner: no MOVED, the history accumulates."""
    import asyncio

    import redis

    sessions = _sessions_on_every_node(cluster, "default", "client-")
    entry = cluster[0]
    for owner, session in sessions.items():
        first = asyncio.run(_merge_on(entry, "default", session, ["car-1"], 0.0, cluster=True))
        second = asyncio.run(_merge_on(entry, "default", session, ["car-1"], 0.1, cluster=True))
        assert not first.held_before and second.held_before
        assert second.tracks["car-1"].points[:, 0].tolist() == [0.0, 0.1]
        index, _ = _store(entry).keys("default", session)
        assert redis.Redis(port=owner).exists(index) == 1


def test_a_cluster_client_with_no_node_up_degrades_and_backs_off() -> None:
    """The cluster client's own errors (no node reachable) are an unavailable store, like a
    plain client's connection error: the request is answered without the cache."""
    import asyncio

    from pop.service.state.scoreboard import RedisScoreBoard, ScoreBoardUnavailable, Tally
    from pop.service.state.tracks import TrackStoreUnavailable
    from tests.helpers.processes import free_port

    port = free_port()
    with pytest.raises(TrackStoreUnavailable) as down:
        asyncio.run(_merge_on(port, "default", "s", ["car-1"], 0.0, cluster=True))
    assert down.value.reason == "connection"

    async def publish() -> None:
        board = RedisScoreBoard(f"redis://127.0.0.1:{port}/0", 0.5, 10.0, cluster=True)
        try:
            for reason in ("connection", "backoff"):
                with pytest.raises(ScoreBoardUnavailable) as e:
                    await board.publish("r", 1, "default", {"pop": Tally(requests=1)}, {})
                assert e.value.reason == reason
        finally:
            await board.close()

    asyncio.run(publish())


def test_replicas_on_a_cluster_share_tracks_on_every_node_and_one_ab_report(
    cluster, tmp_path
) -> None:
    """Two real ``pop serve`` processes with ``POP_REDIS_CLUSTER=true`` and ``REDIS_URL``
    naming one node: sessions whose keys live on each of the three nodes, their frames
    alternating between the replicas, get cache hits and the whole history; each replica's
    A/B report (its keys on a node of their own) sums both replicas' requests."""
    import httpx
    import redis

    env = {
        "REDIS_URL": f"redis://127.0.0.1:{cluster[1]}/0",
        "POP_REDIS_CLUSTER": "true",
        "POP_DEFAULT_MODEL": "ab",
    }
    sessions = _sessions_on_every_node(cluster, "default", "replicas-")
    frames = 4
    with (
        ServeProcess(tmp_path / "a.log", env) as a,
        ServeProcess(tmp_path / "b.log", env) as b,
    ):
        clients = [httpx.Client(base_url=f"http://127.0.0.1:{s.port}", timeout=30) for s in (a, b)]

        def ready(client: httpx.Client) -> bool:
            try:
                return client.get("/readyz").status_code == 200
            except httpx.TransportError:
                return False

        assert wait_until(lambda: all(ready(c) for c in clients), 120), a.log() + b.log()
        for client in clients:
            assert client.get("/readyz").json()["track_store"] == {
                "kind": "redis",
                "reachable": True,
            }
        for k in range(frames):
            for session in sessions.values():
                point = {"t": 0.1 * k, "x": 10.0 * 0.1 * k, "y": 0.0, "vx": 10.0, "vy": 0.0}
                body = {
                    "session_id": session,
                    "agents": [{"id": "car", "type": "vehicle", "history": [point]}],
                }
                r = clients[k % 2].post("/v1/predict", json=body)
                assert r.status_code == 200, r.text
                answer = r.json()
                assert answer["cache"] == ("miss" if k == 0 else "hit"), (session, k)
                assert answer["predictions"][0]["history_steps"] == k + 1
        for owner, session in sessions.items():
            index, _ = _store(owner).keys("default", session)
            assert redis.Redis(port=owner).exists(index) == 1, (owner, session)
        board_key = "pop:ab:{ab:default}:tot"
        reports: list[dict] = []

        def settled() -> bool:
            reports[:] = [c.get("/v1/ab/report").json() for c in clients]
            return all(sum(x["requests"] for x in r["arms"]) == frames * 3 for r in reports)

        assert wait_until(settled, 15), reports
        for report in reports:
            assert report["scope"] == "shared"
        assert reports[0]["arms"] == reports[1]["arms"]
        assert redis.Redis(port=_owner(cluster, board_key)).exists(board_key) == 1
        for client in clients:
            client.close()
