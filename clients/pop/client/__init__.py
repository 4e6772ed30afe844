"""The Python SDK of the prediction service: typed requests and results
(:mod:`pop.client.types`) over the public protocols only, never the service's code.

HTTP: :class:`PredictionClient` (blocking) and :class:`AsyncPredictionClient` (asyncio).
gRPC: :class:`GrpcPredictionClient` (blocking), whose :meth:`~GrpcPredictionClient.stream`
opens a :class:`StreamSession`.
"""

from pop.client.grpc import FrameResult, GrpcPredictionClient, StreamSession
from pop.client.http import AsyncPredictionClient, PredictionClient, RetryPolicy
from pop.client.types import (
    ABReport,
    Agent,
    AgentDistance,
    AgentPrediction,
    ArmReport,
    CompareResult,
    Conflict,
    ErrorDetail,
    InternalError,
    InvalidRequest,
    Lane,
    LatencyMs,
    MapInfo,
    Mode,
    ModelInfo,
    ModelPredictions,
    ModelsResult,
    NotFound,
    PayloadTooLarge,
    Point,
    PredictRequest,
    PredictResult,
    ResourceExhausted,
    ServiceError,
    Skipped,
    Timeout,
    TransportError,
    Unavailable,
)

__all__ = [
    "ABReport",
    "Agent",
    "AgentDistance",
    "AgentPrediction",
    "ArmReport",
    "AsyncPredictionClient",
    "CompareResult",
    "Conflict",
    "ErrorDetail",
    "FrameResult",
    "GrpcPredictionClient",
    "InternalError",
    "InvalidRequest",
    "Lane",
    "LatencyMs",
    "MapInfo",
    "Mode",
    "ModelInfo",
    "ModelPredictions",
    "ModelsResult",
    "NotFound",
    "PayloadTooLarge",
    "Point",
    "PredictRequest",
    "PredictResult",
    "PredictionClient",
    "ResourceExhausted",
    "RetryPolicy",
    "ServiceError",
    "Skipped",
    "StreamSession",
    "Timeout",
    "TransportError",
    "Unavailable",
]
