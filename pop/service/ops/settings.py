"""Typed settings from environment variables; README's Settings table lists every one.

The defaults run on a laptop: no ``REDIS_URL`` → the in-process track store, no
``POP_CHECKPOINT_DIR`` → the checkpoints shipped in ``pop/model/checkpoints``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_args

from pop.model.checkpoint import shipped_checkpoint
from pop.service.schemas import ModelName, Route

MODEL_NAMES: tuple[str, ...] = get_args(ModelName)
LOG_FORMATS = ("text", "json")
TRACES = ("off", "otlp")
ROUTES: tuple[str, ...] = get_args(Route)


class SettingsError(ValueError):
    """A setting that cannot be used; the message names the variable."""


@dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    grpc_port: int = 50051
    # plain HTTP with /livez and /readyz only, whatever the TLS settings, for the probes of
    # the orchestrator (pop/service/process.py); None: no such port (the image sets 8081)
    probe_port: int | None = None
    grpc_max_concurrent_rpcs: int = 100
    # gRPC connections (pop/service/rpc/server.py): the server pings an idle client every
    # keepalive_time_s and drops it after keepalive_timeout_s without an answer; it ends every
    # connection after max_connection_age_s (GOAWAY, +-10 % jitter), and calls still open on
    # it get max_connection_age_grace_s more. A ClusterIP Service balances connections, not
    # calls: the age is what spreads a long-lived client over the replicas after a scale-out
    grpc_keepalive_time_s: float = 30.0
    grpc_keepalive_timeout_s: float = 10.0
    grpc_max_connection_age_s: float = 300.0
    grpc_max_connection_age_grace_s: float = 30.0
    checkpoint_dir: Path | None = None
    default_model: str = "pop"
    ab_weights: Mapping[str, float] = field(default_factory=lambda: {"hivt": 0.5, "pop": 0.5})
    torch_threads: int = 1
    redis_url: str | None = None
    redis_timeout_s: float = 0.25
    redis_retry_s: float = 1.0
    # REDIS_URL names one node of a Redis Cluster: the client finds the others and sends each
    # call to its slot's node (tracks and A/B scores; docs/operations.md, "Scale-out")
    redis_cluster: bool = False
    track_ttl_s: float = 30.0
    # memory bounds (docs/operations.md, "Memory bounds"). The in-process track store holds at
    # most this many bytes of tracks, least recently used sessions evicted first
    memory_store_max_bytes: int = 64 << 20
    # in Redis, each tenant's tracks hold at most this many bytes (64 a point): past it that
    # tenant's requests are answered from the history they carry, other tenants' are not
    redis_tenant_max_bytes: int = 64 << 20
    tenant_header: str | None = None
    max_agents: int = 1024
    max_points: int = 1000
    max_lanes: int = 5000
    max_lane_points: int = 2000
    max_map_lanes: int = 200_000
    max_maps: int = 16
    # what one tenant's registered maps hold in memory (lane graphs and their indexes), this
    # one included; a PUT passing it is refused while it is read
    max_map_bytes_per_tenant: int = 128 << 20
    # max_agents agents of 50 points in the point form, all six fields with 6 decimals, plus
    # a 100-lane map: 5.6 MiB compact JSON, 6.3 MiB with json.dumps' spaces, 10.8 MiB
    # indented (the packed form: 4.3 MiB; protobuf: 3.0 MiB); 16 MiB leaves room
    max_body_bytes: int = 16 << 20
    max_map_bytes: int = 64 << 20
    max_gap_s: float = 0.5
    max_staleness_s: float = 0.2
    map_crop_m: float = 100.0
    score_ttl_s: float = 120.0
    score_max_pending: int = 20_000
    # micro-batching (pop/service/inference/batching.py; docs/performance.md chose the defaults)
    max_batch_size: int = 16  # requests per forward pass; 1 turns batching off
    max_queue_delay_ms: float = 0.0  # under load, wait this long for a batch to fill
    max_queue: int = 256  # requests waiting for the worker; past it: 503 / RESOURCE_EXHAUSTED
    # API keys and per-tenant limits (ops/auth.py, ops/limits.py); None = off
    api_keys: str | None = field(default=None, repr=False)  # "key1=tenantA,key2=tenantB"
    api_keys_file: Path | None = None  # the same pairs, one per line or comma separated
    tenant_rps: float | None = None  # token bucket refill per tenant (requests/s)
    tenant_burst: int | None = None  # bucket size; default: max(1, ceil(rps))
    tenant_max_streams: int | None = None  # open gRPC streams per tenant
    log_format: str = "text"  # "json": one JSON object a line (pop/service/ops/logs.py)
    # "otlp": OpenTelemetry spans of the predict-family calls (pop/service/ops/tracing.py), sent
    # where the standard OTEL_EXPORTER_OTLP_* variables say
    traces: str = "off"
    # TLS for both servers (pop/service/ops/tls.py): HTTPS and a secure gRPC port; with a client
    # CA, every client must show a certificate it signed (mutual TLS)
    tls_cert_file: Path | None = None  # PEM: the server's certificate (chain)
    tls_key_file: Path | None = None  # PEM: its private key
    tls_client_ca_file: Path | None = None  # PEM: the CA that signs client certificates

    def __post_init__(self) -> None:
        if self.log_format not in LOG_FORMATS:
            raise SettingsError(f"POP_LOG_FORMAT={self.log_format!r}: use one of {LOG_FORMATS}")
        if self.traces not in TRACES:
            raise SettingsError(f"POP_TRACES={self.traces!r}: use one of {TRACES}")
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise SettingsError("POP_TLS_CERT_FILE and POP_TLS_KEY_FILE: give both or neither")
        if self.tls_client_ca_file is not None and self.tls_cert_file is None:
            raise SettingsError(
                "POP_TLS_CLIENT_CA_FILE: needs POP_TLS_CERT_FILE and POP_TLS_KEY_FILE (mutual "
                "TLS is TLS first)"
            )
        if self.default_model not in ROUTES:
            raise SettingsError(f"POP_DEFAULT_MODEL={self.default_model!r}: use one of {ROUTES}")
        unknown = set(self.ab_weights) - set(MODEL_NAMES)
        if unknown or not self.ab_weights:
            raise SettingsError(
                f"POP_AB_WEIGHTS: arms must be among {MODEL_NAMES}, got {sorted(self.ab_weights)}"
            )
        if any(w < 0 for w in self.ab_weights.values()) or sum(self.ab_weights.values()) <= 0:
            raise SettingsError("POP_AB_WEIGHTS: weights must be >= 0 and not all zero")
        for name in ("port", "grpc_port", "probe_port"):
            port = getattr(self, name)
            if port is not None and not 0 < port < 65536:
                raise SettingsError(f"{_ENV[name]}={port}: not a TCP port")
        if self.probe_port in (self.port, self.grpc_port):
            raise SettingsError(
                f"POP_PROBE_PORT={self.probe_port}: a port of its own, not POP_PORT's or "
                "POP_GRPC_PORT's"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            numeric = isinstance(value, int | float) and not isinstance(value, bool)
            numeric = numeric and f.name not in (
                "port",
                "grpc_port",
                "probe_port",
                "max_staleness_s",
                "max_queue_delay_ms",
            )
            if numeric and value <= 0:
                raise SettingsError(f"{_ENV[f.name]}={value}: must be > 0")
        if self.max_staleness_s < 0:
            raise SettingsError(f"POP_MAX_STALENESS_S={self.max_staleness_s}: must be >= 0")
        if self.max_queue_delay_ms < 0:
            raise SettingsError(f"POP_MAX_QUEUE_DELAY_MS={self.max_queue_delay_ms}: must be >= 0")

    def checkpoint_path(self, name: str) -> Path:
        if self.checkpoint_dir is not None:
            return self.checkpoint_dir / f"{name}.pt"
        return shipped_checkpoint(name)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
        """Settings from ``env`` (default ``os.environ``); ``overrides`` win over both."""
        env = os.environ if env is None else env
        values: dict[str, Any] = {}
        for f in fields(cls):
            raw = env.get(_ENV[f.name])
            if raw is None or raw == "":
                continue
            parse = _PARSERS.get(f.name) or _PARSE_BY_TYPE[str(f.type)]
            try:
                values[f.name] = parse(raw)
            except ValueError as e:
                raise SettingsError(f"{_ENV[f.name]}={raw!r}: {e}") from e
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


def parse_weights(raw: str) -> dict[str, float]:
    """``"hivt=0.5,pop=0.5"`` → ``{"hivt": 0.5, "pop": 0.5}``."""
    weights: dict[str, float] = {}
    for part in raw.split(","):
        name, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"expected name=weight, got {part!r}")
        weights[name.strip()] = float(value)
    return weights


def _optional_str(raw: str) -> str | None:
    return raw or None


def _bool(raw: str) -> bool:
    value = raw.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError("use true or false")


_ENV = {f.name: f"POP_{f.name.upper()}" for f in fields(Settings)}
_ENV["redis_url"] = "REDIS_URL"
_PARSE_BY_TYPE: dict[str, Callable[[str], Any]] = {
    "str": str,
    "bool": _bool,
    "int": int,
    "float": float,
    "str | None": _optional_str,
    "float | None": float,
    "int | None": int,
    "Path | None": Path,
}
_PARSERS: dict[str, Callable[[str], Any]] = {"ab_weights": parse_weights}


def env_names() -> dict[str, str]:
    """Setting name → environment variable (for docs and the CLI help)."""
    return dict(_ENV)
