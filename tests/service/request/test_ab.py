"""A/B routing (sticky per session, weighted) and online scoring, end to end over HTTP."""

from __future__ import annotations

import random
import shutil
import time
from collections import Counter

import numpy as np
import pytest

from pop.service.request.ab import Router
from tests.helpers.processes import serve
from tests.helpers.scenes import av2_agents, av2_map


def test_router_is_sticky_and_splits_by_weight() -> None:
    router = Router({"hivt": 3, "pop": 7}, rng=random.Random(0))
    assert router.weights == {"hivt": 0.3, "pop": 0.7}
    arms = [router.choose("default", f"session-{k}") for k in range(20_000)]
    assert abs(arms.count("hivt") / len(arms) - 0.3) < 0.015
    assert arms == [router.choose("default", f"session-{k}") for k in range(20_000)]
    per_request = Counter(router.choose("default", None) for _ in range(20_000))
    assert abs(per_request["hivt"] / 20_000 - 0.3) < 0.015
    assert {Router({"hivt": 0, "pop": 1}).choose("t", f"s{k}") for k in range(100)} == {"pop"}
    # the tenant is part of the hash: the same session name may land elsewhere for another
    assert any(router.choose("a", f"s{k}") != router.choose("b", f"s{k}") for k in range(50))


def test_ab_requests_are_sticky_per_session_and_split_within_tolerance(registry) -> None:
    point = {"t": 0.0, "x": 0.0, "y": 0.0, "vx": 10.0, "vy": 0.0}
    agents = [{"id": "1", "type": "vehicle", "history": [point]}]
    with serve(registry, ab_weights={"hivt": 0.3, "pop": 0.7}, default_model="ab") as server:
        first = {}
        for k in range(120):
            body = {"session_id": f"ab-{k}", "agents": agents}
            first[k] = server.predict({**body, "model": "ab"})["model"]
            assert server.predict(body)["model"] == first[k]  # the default policy is "ab" here
        share = sum(arm == "hivt" for arm in first.values()) / len(first)
        assert abs(share - 0.3) < 0.12, share
        assert server.metric("pop_ab_routed_total", model="hivt") == 2 * share * 120
        explicit = server.predict({"session_id": "ab-0", "model": "pop", "agents": agents})
        assert explicit["model"] == "pop"  # naming a model overrides the policy
        report = server.http.get("/v1/ab/report").json()
        assert report["weights"] == {"hivt": 0.3, "pop": 0.7}
        requests = {arm["model"]: arm["requests"] for arm in report["arms"]}
        assert requests == {"hivt": 2 * share * 120, "pop": 240 - 2 * share * 120 + 1}


def test_online_scoring_of_a_replayed_av2_scene_matches_an_independent_ade(
    registry, av2_scene
) -> None:
    """Two sessions (one per arm) stream the scene frame by frame; once a prediction's
    6 s have been observed, the service scores it. The test scores the same predictions
    itself against the recorded positions."""
    scene = av2_scene
    full = [scene.agents.ids[i] for i in np.flatnonzero(scene.agents.valid.all(axis=1))]
    assert len(full) >= 3  # agents seen for all 110 steps: every prediction gets scored
    row = {agent_id: i for i, agent_id in enumerate(scene.agents.ids)}
    served: dict[str, list[tuple[int, dict]]] = {"hivt": [], "pop": []}
    with serve(registry) as server:
        assert server.http.put("/v1/maps/av2", json=av2_map(scene)).status_code == 201
        for step in range(110):
            for model in served:
                body = {
                    "model": model,
                    "session_id": f"replay-{model}",
                    "map_id": "av2",
                    "agents": av2_agents(scene, range(step, step + 1), set(full)),
                }
                response = server.predict(body)
                served[model] += [(step, p) for p in response["predictions"]]
        report = {arm["model"]: arm for arm in server.http.get("/v1/ab/report").json()["arms"]}
        ade_count = server.metric("pop_online_ade_meters_count", model="pop", mode="top")

    for model, predictions in served.items():
        errors = []
        for step, p in predictions:
            if step + 60 > 109:
                continue  # its horizon has not passed by the last frame: still pending
            truth = scene.agents.position[row[p["agent_id"]], step + 1 : step + 61].astype(float)
            modes = np.array([m["trajectory"] for m in p["modes"]])
            dist = np.linalg.norm(modes - truth, axis=-1)  # (K, 60)
            best = int(np.argmin(dist[:, -1]))  # AV2: the best mode is the one of least FDE
            errors.append([dist[best].mean(), dist[best, -1], dist[0].mean(), dist[0, -1]])
        expected = np.mean(errors, axis=0)
        arm = report[model]
        assert arm["requests"] == 110
        assert arm["scored_predictions"] == len(errors) == 50 * len(full)
        assert arm["pending_predictions"] == 60 * len(full) and arm["unscorable_predictions"] == 0
        got = [arm[k] for k in ("mean_min_ade", "mean_min_fde", "mean_top_ade", "mean_top_fde")]
        np.testing.assert_allclose(got, expected, atol=1e-3)
        assert arm["latency_ms"]["p50"] > 0
    assert ade_count == 50 * len(full)
    assert report["pop"]["mean_top_ade"] >= report["pop"]["mean_min_ade"] - 1e-9


@pytest.mark.parametrize("reason", ["horizon", "expiry"])
def test_a_prediction_whose_agent_vanished_is_scored_on_what_was_seen(registry, reason) -> None:
    """A car seen for 1 s of its prediction's 6 s: scored on those 10 steps, once the
    session's time passes the horizon, or when the prediction expires."""
    with serve(registry, score_ttl_s=0.5 if reason == "expiry" else 120.0) as server:

        def frame(t: float, car: bool, predict: bool = False) -> dict:
            agent_id, x = ("car", 10.0 * t) if car else ("other", 0.0)
            point = {"t": t, "x": x, "y": 0.0, "vx": 10.0, "vy": 0.0}
            agents = [{"id": agent_id, "type": "vehicle", "history": [point], "predict": predict}]
            return {"model": "pop", "session_id": "vanish", "agents": agents}

        [car] = server.predict(frame(0.0, car=True, predict=True))["predictions"]
        for k in range(1, 11):
            server.predict(frame(0.1 * k, car=True))
        if reason == "expiry":
            time.sleep(0.6)
            server.predict(frame(1.1, car=False))
        else:
            for k in range(11, 61):
                server.predict(frame(0.1 * k, car=False))
        [arm] = [a for a in server.http.get("/v1/ab/report").json()["arms"] if a["model"] == "pop"]

    truth = np.array([[10.0 * (0.1 * k), 0.0] for k in range(1, 11)])
    dist = np.linalg.norm(
        np.array([m["trajectory"] for m in car["modes"]])[:, :10] - truth, axis=-1
    )
    best = int(np.argmin(dist[:, -1]))
    assert arm["scored_predictions"] == 1 and arm["pending_predictions"] == 0
    assert arm["mean_top_ade"] == pytest.approx(dist[0].mean(), abs=1e-3)
    assert arm["mean_top_fde"] == pytest.approx(dist[0, -1], abs=1e-3)
    assert arm["mean_min_ade"] == pytest.approx(dist[best].mean(), abs=1e-3)


def test_an_arm_that_is_not_ready_gets_no_traffic_and_the_report_says_so(tmp_path) -> None:
    """Issue 20, finding 8: with pop's checkpoint missing, ``model: "ab"`` sent the sessions
    of pop's arm to it, each a 503. Now every A/B request is served by the ready arm, the
    answer and the metrics say which arm it stood in for, and the report (HTTP and gRPC) says
    that pop is not ready and gets no traffic; a request naming pop still gets its 503."""
    import grpc

    from pop.model.checkpoint import shipped_checkpoint
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings
    from pop.v1 import prediction_pb2 as pb
    from pop.v1 import prediction_pb2_grpc as pb_grpc
    from tests.helpers.messages import request_message
    from tests.helpers.processes import LiveServer, wait_until

    for suffix in (".pt", ".json"):
        shutil.copy(shipped_checkpoint("hivt").with_suffix(suffix), tmp_path)
    point = {"t": 0.0, "x": 0.0, "y": 0.0, "vx": 10.0, "vy": 0.0}
    agents = [{"id": "1", "type": "vehicle", "history": [point]}]
    settings = Settings(checkpoint_dir=tmp_path, ab_weights={"hivt": 0.5, "pop": 0.5})
    with LiveServer(assemble(settings), wait_ready=False) as server:
        assert wait_until(lambda: server.http.get("/readyz").json()["status"] == "failed", 60)
        stood_in = 0
        with grpc.insecure_channel(server.grpc_target) as channel:
            stub = pb_grpc.PredictionServiceStub(channel)
            for k in range(40):
                body = {"model": "ab", "session_id": f"ab-{k}", "agents": agents}
                answer = server.predict(body)  # 200, or it fails here
                assert answer["model"] == "hivt"
                over_grpc = stub.Predict(request_message(body), timeout=30)
                assert over_grpc.model == "hivt"
                fallback = answer.get("ab_fallback_from")  # absent unless an arm stood in
                assert fallback in (None, "pop")
                assert over_grpc.ab_fallback_from == (fallback or "")
                assert over_grpc.HasField("ab_fallback_from") == (fallback is not None)
                stood_in += fallback == "pop"
            report = {a.model: a for a in stub.GetABReport(pb.GetABReportRequest()).arms}
        assert 0 < stood_in < 40  # the sessions of pop's arm, and only those
        assert server.metric("pop_ab_fallbacks_total", model="pop", served="hivt") == 2 * stood_in
        assert server.metric("pop_ab_routed_total", model="hivt") == 80
        assert server.metric("pop_ab_routed_total", model="pop") == 0
        named = server.http.post("/v1/predict", json={"model": "pop", "agents": agents})
        assert named.status_code == 503 and named.json()["error"] == "model_unavailable"

        arms = {a["model"]: a for a in server.http.get("/v1/ab/report").json()["arms"]}
        assert arms["pop"]["weight"] == 0.5 and arms["pop"]["ready"] is False
        assert arms["pop"]["routed_weight"] == 0.0
        assert arms["pop"]["not_ready"] == "checkpoint pop.pt: checkpoint file not found"
        assert arms["hivt"]["ready"] is True and arms["hivt"]["routed_weight"] == 1.0
        assert arms["hivt"]["not_ready"] is None and arms["hivt"]["requests"] == 80
        assert not report["pop"].ready and report["pop"].routed_weight == 0.0
        assert report["pop"].not_ready == arms["pop"]["not_ready"]
        assert report["hivt"].ready and report["hivt"].routed_weight == 1.0
        assert not report["hivt"].HasField("not_ready")
