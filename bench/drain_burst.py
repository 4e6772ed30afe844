"""SIGTERM under a heavy burst (issue 31, finding 3), repeated: every call or upload begun
before the signal must finish, and every open stream must end UNAVAILABLE.

    python bench/drain_burst.py [--runs 20] [--http 120] [--grpc 40] [--streams 4]
                                [--uploads 2] [--agents 48] [--signal-after 0.5]

Each run starts a real ``pop serve`` process (in-process track store), then, against it:
``--streams`` gRPC streams sending a frame every ``STREAM_PERIOD_S``; ``--uploads`` slow HTTP
predicts whose bodies trickle in over ``UPLOAD_S`` (begun before the signal, still arriving
after it); then a burst of ``--http`` HTTP and ``--grpc`` gRPC predicts of ``--agents``
vehicles with 5 s histories, every one started before the signal; then SIGTERM
``--signal-after`` s later. No client retries: what is counted is the server's own answer.

Outcomes: a call either finished (200 / OK) or was refused retryably before anything ran
(HTTP 503 ``draining`` with ``Retry-After``; gRPC UNAVAILABLE ``draining`` before any header,
with a pushback), which the SDK sends again. Anything else is a failure: a reset or refused
connection (ReadError, RemoteProtocolError, ConnectError), another status, a gRPC call ended
CANCELLED or INTERNAL, a stream that did not end UNAVAILABLE, an upload refused. One kind
of INTERNAL is counted apart ("write races"): grpc.aio's own error for a write its client
began as the stream's status arrived (``WRITE_RACE``), which hides the UNAVAILABLE the
server sent; the SDK's streams (blocking gRPC) never see it. The table has one row per run
and the server's drain line (calls in flight at the signal, how long the drain took).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import signal
import sys
import tempfile
from collections import Counter
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from servers import ServerProcess  # noqa: E402

from pop.v1 import prediction_pb2 as pb  # noqa: E402
from pop.v1 import prediction_pb2_grpc as pb_grpc  # noqa: E402
from tests.helpers.messages import burst_body, request_message  # noqa: E402

STREAM_PERIOD_S = 0.05  # each stream's frame period
UPLOAD_S = 1.5  # how long each slow upload's body takes to arrive
UPLOAD_PIECES = 15
NO_RETRIES = [("grpc.enable_retries", 0)]  # the server's own answer, not a client's retry
DRAINING = "draining"
DRAIN_LINE = re.compile(
    r"drain: (\d+) of the (\d+) calls in flight at the signal finished in ([\d.]+) s"
)
OK, REFUSED = "ok", "refused"  # the outcomes that are no failure
# grpc.aio's INTERNAL "Internal error from Core" for a write that its client began as the
# stream's status arrived (grpc/grpc#36066): the client's own failed write, which hides
# the status the server sent. The SDK's streams (blocking gRPC) do not see it.
WRITE_RACE = "SendMessageOperation"


@dataclass
class Burst:
    http: int = 120
    grpc: int = 40
    streams: int = 4
    uploads: int = 2
    agents: int = 48
    signal_after_s: float = 0.5


@dataclass
class RunOutcome:
    """What each kind of call ended with: outcome → count (``ok``, ``refused``, or what
    failed: an exception's type, a status, a gRPC code)."""

    http: Counter[str] = field(default_factory=Counter)
    uploads: Counter[str] = field(default_factory=Counter)
    grpc: Counter[str] = field(default_factory=Counter)
    streams: Counter[str] = field(default_factory=Counter)  # the code each stream ended with
    frames: int = 0  # stream frames answered
    write_races: int = 0  # streams that ended INTERNAL for their client's own write
    exit_code: int | None = None
    drain: dict[str, float] = field(default_factory=dict)  # in_flight, finished, seconds

    def failures(self) -> dict[str, int]:
        """Every outcome that is a failure, by transport and what it was."""
        failed: dict[str, int] = {}
        for kind in ("http", "uploads", "grpc"):
            for outcome, n in getattr(self, kind).items():
                # an upload began before the signal: it must finish, not be refused
                if outcome != OK and (outcome != REFUSED or kind == "uploads"):
                    failed[f"{kind} {outcome}"] = n
        for outcome, n in self.streams.items():
            if outcome != "UNAVAILABLE":
                failed[f"stream {outcome}"] = n
        return failed


def http_outcome(answer: httpx.Response) -> str:
    if answer.status_code == 200:
        return OK
    if answer.status_code == 503 and answer.headers.get("retry-after"):
        try:
            if answer.json().get("error") == DRAINING:
                return REFUSED
        except ValueError:
            pass
    return f"status {answer.status_code}"


def grpc_outcome(error: grpc.aio.AioRpcError) -> str:
    began = "x-request-id" in dict(error.initial_metadata() or ())
    trailers = dict(error.trailing_metadata() or ())
    if (
        error.code() == grpc.StatusCode.UNAVAILABLE
        and not began  # no header sent: gRPC's retry policy may send it again
        and trailers.get("pop-error-code") == DRAINING
        and "grpc-retry-pushback-ms" in trailers
    ):
        return REFUSED
    return f"{error.code().name} {error.details()!r}"


def _stream_frames(session: str) -> Iterator[pb.StreamFrame]:
    k = 0
    while True:
        t = round(0.1 * k, 3)
        body = {
            "session_id": session,
            "timestamp": t,
            "agents": [{"id": "v", "type": "vehicle", "history": [{"t": t, "x": k, "y": 0.0}]}],
        }
        yield pb.StreamFrame(sequence=k, request=request_message(body))
        k += 1


def run_once(burst: Burst, log_path: Path) -> RunOutcome:
    """One server, the streams, the uploads, the burst and the signal; what every call got."""
    with ServerProcess(log_path=log_path, log_level="info") as server:
        assert server.proc is not None
        outcome = asyncio.run(_against(server, burst))
        outcome.exit_code = server.proc.wait(60)
        server.proc = None  # it has exited: nothing left for ServerProcess to stop
    found = DRAIN_LINE.search(log_path.read_text())
    if found:
        finished, in_flight, seconds = found.groups()
        outcome.drain = {
            "in_flight": int(in_flight),
            "finished": int(finished),
            "s": float(seconds),
        }
    return outcome


async def _against(server: ServerProcess, burst: Burst) -> RunOutcome:
    """The calls of one run, all from one asyncio loop, as one client program would send
    them (its loop busy reading the answers while the streams write)."""
    outcome = RunOutcome()
    body = burst_body(burst.agents)
    raw, message = json.dumps(body).encode(), request_message(body)
    headers = {"content-type": "application/json"}
    url = f"{server.url}/v1/predict"
    channel = grpc.aio.insecure_channel(server.grpc_target, options=NO_RETRIES)
    await asyncio.wait_for(channel.channel_ready(), 10)
    stub = pb_grpc.PredictionServiceStub(channel)
    # httpx's default pool (100 connections, 20 kept alive): the calls past 100 wait in the
    # client, then go over the connections the first ones leave, or new ones
    http = httpx.AsyncClient(timeout=60)

    async def stream(k: int, opened: asyncio.Event) -> None:
        # what a simulator does: writes a frame every period, reads the answers as they come
        call = stub.StreamPredict()

        async def write() -> None:
            for frame in _stream_frames(f"drain-{k}"):
                if call.done():
                    return
                try:
                    await call.write(frame)
                except (grpc.RpcError, asyncio.InvalidStateError):
                    return  # the call has ended: its status says how
                await asyncio.sleep(STREAM_PERIOD_S)

        writer = asyncio.ensure_future(write())
        try:
            async for _ in call:
                opened.set()
                outcome.frames += 1
            outcome.streams["OK"] += 1  # ended without an error: not what a drain says
        except grpc.aio.AioRpcError as e:
            if e.code() == grpc.StatusCode.INTERNAL and WRITE_RACE in (
                e.debug_error_string() or ""
            ):
                outcome.write_races += 1  # the client's own write failed: see WRITE_RACE
            else:
                outcome.streams[e.code().name] += 1
        writer.cancel()

    async def upload() -> None:
        piece = -(-len(raw) // UPLOAD_PIECES)

        async def slowly() -> AsyncIterator[bytes]:
            for at in range(0, len(raw), piece):
                yield raw[at : at + piece]
                await asyncio.sleep(UPLOAD_S / UPLOAD_PIECES)

        try:
            outcome.uploads[
                http_outcome(await http.post(url, content=slowly(), headers=headers))
            ] += 1
        except httpx.HTTPError as e:
            outcome.uploads[type(e).__name__] += 1

    async def http_call() -> None:
        try:
            outcome.http[http_outcome(await http.post(url, content=raw, headers=headers))] += 1
        except httpx.HTTPError as e:
            outcome.http[type(e).__name__] += 1

    async def grpc_call() -> None:
        try:
            await stub.Predict(message, timeout=60)
            outcome.grpc[OK] += 1
        except grpc.aio.AioRpcError as e:
            outcome.grpc[grpc_outcome(e)] += 1

    opened = [asyncio.Event() for _ in range(burst.streams)]
    streams = [asyncio.ensure_future(stream(k, e)) for k, e in enumerate(opened)]
    await asyncio.wait_for(asyncio.gather(*(e.wait() for e in opened)), 30)
    uploads = [asyncio.ensure_future(upload()) for _ in range(burst.uploads)]
    await asyncio.sleep(0.1)  # the uploads' headers are in: they have begun
    calls = [asyncio.ensure_future(http_call()) for _ in range(burst.http)]
    calls += [asyncio.ensure_future(grpc_call()) for _ in range(burst.grpc)]
    await asyncio.sleep(burst.signal_after_s)
    assert server.proc is not None
    server.proc.send_signal(signal.SIGTERM)
    await asyncio.wait_for(asyncio.gather(*calls, *uploads), 90)
    await asyncio.wait_for(asyncio.gather(*streams), 30)
    await http.aclose()
    await channel.close()
    return outcome


def _cell(counts: Counter[str]) -> str:
    return " ".join(f"{n} {what}" for what, n in sorted(counts.items()))


def table(runs: list[RunOutcome]) -> str:
    lines = [
        "| run | HTTP | uploads | gRPC | streams ended | write races | frames | in flight at "
        "signal | drain s | failed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, run in enumerate(runs, 1):
        failed = run.failures()
        lines.append(
            f"| {k} | {_cell(run.http)} | {_cell(run.uploads)} | {_cell(run.grpc)} "
            f"| {_cell(run.streams)} | {run.write_races} | {run.frames} "
            f"| {run.drain.get('in_flight', '-')} "
            f"| {run.drain.get('s', '-')} | {sum(failed.values())} "
            f"{', '.join(f'{n} {w}' for w, n in failed.items())} |"
        )
    total = sum(sum(r.failures().values()) for r in runs)
    races = sum(r.write_races for r in runs)
    lines.append(f"| all {len(runs)} | | | | | {races} | | | | {total} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--http", type=int, default=Burst.http)
    parser.add_argument("--grpc", type=int, default=Burst.grpc)
    parser.add_argument("--streams", type=int, default=Burst.streams)
    parser.add_argument("--uploads", type=int, default=Burst.uploads)
    parser.add_argument("--agents", type=int, default=Burst.agents)
    parser.add_argument("--signal-after", type=float, default=Burst.signal_after_s)
    args = parser.parse_args()
    burst = Burst(args.http, args.grpc, args.streams, args.uploads, args.agents, args.signal_after)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            runs.append(run_once(burst, Path(tmp) / f"serve-{k}.log"))
            print(f"run {k + 1}: {runs[-1].failures() or 'no failure'}", flush=True)
    print(table(runs))
    return 0 if all(not r.failures() for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
