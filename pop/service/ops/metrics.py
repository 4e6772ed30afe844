"""Prometheus metrics, one registry per app (so several apps in one process never clash).

Names follow Prometheus conventions (``_total`` counters, ``_seconds``/``_meters``
histograms); ``route`` is the route template, never the raw path, to bound cardinality.
"""

from __future__ import annotations

import time

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    GCCollector,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)

LATENCY_BUCKETS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
QUEUE_BUCKETS = (0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
STAGE_BUCKETS = (0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
# one predict request's stages, in order (StageTimes); features, network and world are the
# model's steps for the request's batch (pop.model.predictor.NeuralPredictor.predict's timings)
STAGES = (
    "parse", "validate", "cache", "scene", "queue", "features", "network", "world", "respond",
    "render",
)  # fmt: skip
ERROR_BUCKETS_M = (0.1, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0, 50.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        # the process's own: CPU seconds, resident and virtual memory, open files, start time
        # (process_*), the interpreter (python_info) and the collector's passes (python_gc_*)
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        GCCollector(registry=r)
        self.requests = Counter(
            "pop_requests", "HTTP requests", ["route", "method", "model", "status"], registry=r
        )
        self.latency = Histogram(
            "pop_request_duration_seconds",
            "HTTP request latency",
            ["route", "method", "model", "status"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "pop_inference_duration_seconds",
            "model forward time per request",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        # the micro-batcher (inference/batching.py): queue and compute split as Triton does
        self.queue_time = Histogram(
            "pop_queue_duration_seconds",
            "time a request waited for the inference worker (model 'none': unbatched calls)",
            ["model"],
            buckets=QUEUE_BUCKETS,
            registry=r,
        )
        self.compute_time = Histogram(
            "pop_batch_compute_duration_seconds",
            "forward time of one batch (features, network, world frame)",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage_time = Histogram(
            "pop_stage_duration_seconds",
            "one predict request's time per stage (parse, validate, cache, scene, queue, "
            "features, network, world, respond, render) and transport (http, grpc, grpc_stream)",
            ["stage", "transport"],
            buckets=STAGE_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "pop_batch_size", "requests per forward pass", ["model"], buckets=BATCH_BUCKETS,
            registry=r,
        )  # fmt: skip
        self.queue_depth = Gauge(
            "pop_queue_depth", "requests waiting for the inference worker", registry=r
        )
        self.batch_rejected = Counter(
            "pop_queue_rejected", "requests refused because the inference queue was full",
            registry=r,
        )  # fmt: skip
        self.cache = Counter(
            "pop_cache_lookups",
            "track cache lookups by result (hit, miss, unavailable)",
            ["result"],
            registry=r,
        )
        self.cache_errors = Counter(
            "pop_cache_errors",
            "track cache failures by reason (timeout, connection, error, backoff; budget: "
            "Redis refused a write past its tenant's POP_REDIS_TENANT_MAX_BYTES)",
            ["reason"],
            registry=r,
        )
        self.track_evictions = Counter(
            "pop_track_evictions",
            "sessions the in-process track store evicted, least recently written first, to "
            "stay within POP_MEMORY_STORE_MAX_BYTES",
            registry=r,
        )
        self.track_store_bytes = Gauge(
            "pop_track_store_bytes", "bytes of tracks the in-process track store holds", registry=r
        )
        self.ab_routed = Counter(
            "pop_ab_routed", "requests routed by the A/B policy", ["model"], registry=r
        )
        self.ab_fallbacks = Counter(
            "pop_ab_fallbacks",
            "A/B requests whose arm (model) was not ready, served by a ready arm (served)",
            ["model", "served"],
            registry=r,
        )
        self.ab_publications = Counter(
            "pop_ab_publications",
            "publications of A/B tallies to the scoreboard, one per tenant and flush (with "
            "Redis one script call each, on no request's path), by outcome (ok, failed)",
            ["outcome"],
            registry=r,
        )
        self.online_ade = Histogram(
            "pop_online_ade_meters",
            "online score: ADE of served predictions on the observed future steps",
            ["model", "mode"],
            buckets=ERROR_BUCKETS_M,
            registry=r,
        )
        self.online_fde = Histogram(
            "pop_online_fde_meters",
            "online score: FDE at the last observed future step",
            ["model", "mode"],
            buckets=ERROR_BUCKETS_M,
            registry=r,
        )
        self.model_ready = Gauge(
            "pop_model_ready", "1 once the model is loaded and warmed up", ["model"], registry=r
        )

        self.grpc_requests = Counter(
            "pop_grpc_requests",
            "gRPC calls by method and status code",
            ["method", "code"],
            registry=r,
        )
        self.grpc_latency = Histogram(
            "pop_grpc_request_duration_seconds",
            "gRPC call latency (a stream: its whole life)",
            ["method", "code"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.grpc_streams_open = Gauge(
            "pop_grpc_streams_open", "StreamPredict streams open now", registry=r
        )
        # pop/service/ops/auth.py: calls refused before anything ran (no key, tenant over a limit)
        self.refused = Counter(
            "pop_refused",
            "calls refused before they ran, by transport and reason (the error code: "
            "unauthenticated, rate_limited, malformed_request, invalid_request, draining)",
            ["transport", "reason"],
            registry=r,
        )
        # pop/service/ops/admission.py: what a drain waits for (open paths not counted)
        self.calls_in_flight = Gauge(
            "pop_calls_in_flight",
            "calls begun and not yet ended, by transport (http, grpc; a stream: while open)",
            ["transport"],
            registry=r,
        )
        self.grpc_frames = Counter(
            "pop_grpc_stream_frames",
            "StreamPredict frames answered, by outcome (ok, error)",
            ["outcome"],
            registry=r,
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)


class StageTimes:
    """One predict request's stages (:data:`STAGES`), each as its ``perf_counter`` start and
    end: observed into ``pop_stage_duration_seconds`` once the answer is rendered, and the
    request's stage spans when traces are on (:mod:`pop.service.ops.tracing`). Nothing per agent."""

    __slots__ = ("transport", "spans", "_mark")

    def __init__(self, transport: str) -> None:
        self.transport = transport
        self.spans: list[tuple[str, float, float]] = []  # (stage, start, end), any order
        self._mark = time.perf_counter()

    def start(self) -> None:
        """Begin timing the next stage (:meth:`lap` ends it)."""
        self._mark = time.perf_counter()

    def lap(self, stage: str) -> None:
        """The time since :meth:`start` (or the previous lap) goes to ``stage``."""
        now = time.perf_counter()
        self.add(stage, self._mark, now)
        self._mark = now

    def add(self, stage: str, start: float, end: float) -> None:
        self.spans.append((stage, start, end))

    @property
    def seconds(self) -> dict[str, float]:
        """Seconds per stage, a stage recorded twice summed."""
        out: dict[str, float] = {}
        for stage, start, end in self.spans:
            out[stage] = out.get(stage, 0.0) + end - start
        return out

    def observe(self, metrics: Metrics) -> None:
        for stage, seconds in self.seconds.items():
            metrics.stage_time.labels(stage, self.transport).observe(seconds)
