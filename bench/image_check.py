"""The container image built and run on this machine, where no registry and no PyTorch index
can be reached and no container runtime runs (issue 31, item 1): a Debian base made from
Debian's packages, the torch wheel on disk, ``make image`` with buildah, then ``pop serve``
from the image as its own user on loopback ports, predictions over HTTP and gRPC, and a stop
with the image's stop signal. Prints a table of what it took; exits 1 if a step fails.

    python bench/image_check.py [--tag localhost/pop-prediction-service:check] [--reuse-base]
                                [--work DIR] [--json FILE]

Needs root, ``buildah`` and ``mmdebstrap`` (``apt-get install -y buildah mmdebstrap``), and
this machine's pip able to fetch ``torch==2.13.0`` (CPU) and the lock's packages.

1. base: ``mmdebstrap --variant=minbase bookworm`` with Debian's Python 3.11 (``python3``,
   ``python3-venv``, ``python-is-python3``) and ``passwd`` (``useradd``), imported into buildah
   (``buildah from scratch``, the tarball added, committed as ``localhost/pop-base:bookworm``);
   ``--reuse-base`` keeps one made before;
2. torch: ``pip download torch==<pyproject's pin> -c requirements.lock`` with this machine's pip
   and its configuration (the CPU wheel lies on disk), written as a PEP 503 index, the image's
   ``TORCH_INDEX_URL``;
3. ``make image`` with ``buildah bud --isolation chroot --format docker`` (docker format: it keeps
   the HEALTHCHECK), ``BASE_IMAGE`` that base, the torch index mounted read-only, and pip's
   route to PyPI here (``PIP_INDEX_URL``, ``PIP_CERT``: what ``pip config list`` says, the CA
   bundle mounted read-only), no layer cache, so the time is a whole build;
4. ``buildah run --isolation chroot`` of the image's entrypoint and command, as the image's user,
   in its working directory with its environment, ``POP_HOST=127.0.0.1`` and free ports (chroot
   isolation shares this machine's network); ``/readyz`` polled until ready; the server's uid
   read from /proc; the image's HEALTHCHECK command run inside; ``pop`` and ``hivt`` asked over
   HTTP and gRPC with the SDK; the image's stop signal sent to the server process (``buildah
   run`` kills its child instead of passing a signal on), which must drain and exit 0.
"""

from __future__ import annotations

import argparse
import hashlib
import html
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from servers import REPO, free_ports  # noqa: E402

BASE_TAG = "localhost/pop-base:bookworm"
# Debian's Python 3.11 with venv (the Dockerfile's `python -m venv`) and useradd (its runtime)
BASE_PACKAGES = ("python3", "python3-venv", "python-is-python3", "passwd")
# where the build sees the torch index and pip's CA bundle (read-only mounts)
TORCH_INDEX_MOUNT = "/mnt/torch-index"
PIP_CERT_MOUNT = "/mnt/pip-ca.pem"
READY_TIMEOUT_S = 180.0
STOP_TIMEOUT_S = 30.0  # past the server's 10 s drain (pop/service/process.py GRACE_S)


@dataclass
class Report:
    base_s: float | None = None  # mmdebstrap and the import into buildah; None: reused
    base_size: str = ""
    torch_index_s: float = 0.0
    build_s: float = 0.0
    image_size: str = ""  # as `buildah images` gives it (uncompressed layers)
    venv_mib: float = 0.0  # /opt/venv, what the build stage made
    python: str = ""
    ready_s: float = 0.0  # `buildah run` to /readyz 200
    server_uid: int = -1
    healthcheck_rc: int = -1
    http_models: tuple[str, ...] = ()
    grpc_models: tuple[str, ...] = ()
    stop_s: float | None = None  # the stop signal to the end of `buildah run`; None: not in time
    drained: bool = False  # uvicorn's "Finished server process" logged


def run(command: list[str]) -> str:
    """``command`` at nice 10 (the machine is shared), its stdout; raises naming it on failure."""
    done = subprocess.run(["nice", "-n", "10", *command], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{shlex.join(command)}: exit {done.returncode}\n{done.stderr[-3000:]}")
    return done.stdout


def image_exists(tag: str) -> bool:
    inspect = subprocess.run(["buildah", "inspect", "--type", "image", tag], capture_output=True)
    return inspect.returncode == 0


def image_size(tag: str) -> str:
    return run(["buildah", "images", "--format", "{{.Size}}", tag]).strip()


def make_base(work: Path) -> float:
    """The Debian base image (``BASE_TAG``) from Debian's packages; seconds taken."""
    started = time.perf_counter()
    tarball = work / "base.tar"
    include = f"--include={','.join(BASE_PACKAGES)}"
    run(["mmdebstrap", "--variant=minbase", include, "bookworm", str(tarball)])
    container = run(["buildah", "from", "scratch"]).strip()
    try:
        run(["buildah", "add", container, str(tarball), "/"])
        run(["buildah", "config", "--cmd", '["python3"]', container])
        run(["buildah", "commit", "--rm", container, BASE_TAG])
    except BaseException:
        subprocess.run(["buildah", "rm", container], capture_output=True)
        raise
    tarball.unlink()
    return time.perf_counter() - started


def pip_settings() -> dict[str, str]:
    """This machine's pip configuration (``pip config list``: files, then the environment,
    the later winning, as pip reads them), keyed by option name."""
    out = run([sys.executable, "-m", "pip", "config", "list"])
    settings = {}
    for line in out.splitlines():
        key, _, value = line.partition("=")
        settings[key.rpartition(".")[2]] = value.strip().strip("'\"")
    return settings


def torch_pin() -> str:
    pin = re.search(r'"torch==([^"]+)"', (REPO / "pyproject.toml").read_text())
    assert pin, "pyproject.toml: no torch== pin"
    return pin.group(1)


def torch_index(path: Path) -> None:
    """torch at its pin and its dependencies at their locked versions, fetched by this machine's
    pip, as a PEP 503 index in ``path`` (one folder per project, linking ../files/ with hashes)."""
    files = path / "files"
    run([sys.executable, "-m", "pip", "download", "--quiet", "--dest", str(files),
         f"torch=={torch_pin()}", "-c", str(REPO / "requirements.lock")])  # fmt: skip
    for wheel in sorted(files.glob("*.whl")):
        project = path / re.sub(r"[-_.]+", "-", wheel.name.split("-")[0]).lower()
        project.mkdir(exist_ok=True)
        digest = hashlib.sha256(wheel.read_bytes()).hexdigest()
        href = f"../files/{urllib.parse.quote(wheel.name)}#sha256={digest}"
        link = f'<a href="{href}">{html.escape(wheel.name)}</a>'
        (project / "index.html").write_text(f"<!DOCTYPE html><html><body>{link}</body></html>\n")


def build(tag: str, index: Path, pip: dict[str, str], log: Path) -> None:
    """``make image`` with buildah, from the local base and torch index, through pip's route."""
    options = [
        "--layers=false",
        "--build-arg", f"BASE_IMAGE={BASE_TAG}",
        "--build-arg", f"TORCH_INDEX_URL=file://{TORCH_INDEX_MOUNT}",
        "-v", f"{index}:{TORCH_INDEX_MOUNT}:ro",
    ]  # fmt: skip
    if "index-url" in pip:
        options += ["--build-arg", f"PIP_INDEX_URL={pip['index-url']}"]
    if "cert" in pip:
        options += [
            "--build-arg",
            f"PIP_CERT={PIP_CERT_MOUNT}",
            "-v",
            f"{pip['cert']}:{PIP_CERT_MOUNT}:ro",
        ]
    out = run([
        "make", "-C", str(REPO), "image", f"IMAGE={tag}",
        "IMAGE_BUILD=buildah bud --isolation chroot --format docker",
        f"IMAGE_BUILD_ARGS={shlex.join(options)}",
    ])  # fmt: skip
    log.write_text(out)


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc), nearest first."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue  # gone meanwhile
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        below = children.get(todo.pop(0), [])
        out += below
        todo += below
    return out


def server_process(runner: int, entrypoint: list[str]) -> int:
    """The pid of the image's entrypoint below ``buildah run`` (its python: buildah's
    ``buildah-chroot-exec`` runs it as a child)."""
    for pid in descendants(runner):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        names = [os.path.basename(a.decode()) for a in argv if a]
        if "buildah-chroot-exec" not in names[:1] and entrypoint[0] in names[:2]:
            return pid
    raise RuntimeError(f"no {entrypoint[0]} process below buildah run ({runner})")


def uid_of(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Uid:"):
            return int(line.split()[1])
    raise RuntimeError(f"no Uid for pid {pid}")


def predict_both(http_url: str, grpc_target: str, report: Report) -> None:
    """``pop`` and ``hivt`` over HTTP and over gRPC with the SDK: every agent answered with
    finite 6 s trajectories."""
    from pop.client import Agent, GrpcPredictionClient, Point, PredictionClient, PredictResult

    agents = [
        Agent(f"car{a}", history=[Point(0.1 * k, 8.0 * 0.1 * k, 3.5 * a) for k in range(10)])
        for a in range(3)
    ]

    def check(result: PredictResult, model: str) -> None:
        assert result.model == model, (result.model, model)
        assert {p.agent_id for p in result.predictions} == {a.id for a in agents}
        for p in result.predictions:
            assert p.trajectories.shape[1:] == (60, 2), p.trajectories.shape
            assert np.isfinite(p.trajectories).all(), p.agent_id

    with PredictionClient(http_url, timeout=30) as http:
        for model in ("pop", "hivt"):
            check(http.predict(agents, model=model), model)
            report.http_models += (model,)
    with GrpcPredictionClient(grpc_target, timeout=30) as grpc:
        for model in ("pop", "hivt"):
            check(grpc.predict(agents, model=model), model)
            report.grpc_models += (model,)


def inside(container: str, env: dict[str, str] | None = None) -> list[str]:
    """``buildah run`` in ``container`` (chroot isolation: this machine's network), as the
    image's user, in its working directory, with its environment and ``env``."""
    extra = [a for k, v in (env or {}).items() for a in ("-e", f"{k}={v}")]
    return ["buildah", "run", "--isolation", "chroot", *extra, container, "--"]


def wait_ready(runner: subprocess.Popen, url: str, log: Path) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while True:
        if runner.poll() is not None:
            raise RuntimeError(
                f"pop serve exited ({runner.returncode}):\n{log.read_text()[-3000:]}"
            )
        if time.monotonic() > deadline:
            raise RuntimeError(f"pop serve not ready in {READY_TIMEOUT_S:.0f} s")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.5)


def serve_and_predict(tag: str, work: Path, report: Report) -> None:
    config = json.loads(run(["buildah", "inspect", "--type", "image", tag]))["Docker"]["config"]
    entrypoint = [*config["Entrypoint"], *config["Cmd"]]
    container = run(["buildah", "from", "--pull-never", tag]).strip()
    runner: subprocess.Popen | None = None
    try:
        version = "import platform; print(platform.python_version())"
        report.python = run([*inside(container), "python", "-c", version]).strip()
        report.venv_mib = int(run([*inside(container), "du", "-sk", "/opt/venv"]).split()[0]) / 1024
        port, grpc_port = free_ports(2)
        env = {"POP_HOST": "127.0.0.1", "POP_PORT": str(port), "POP_GRPC_PORT": str(grpc_port)}
        log = work / "serve.log"
        with log.open("w") as out:
            started = time.perf_counter()
            # a session of its own: what is left of it at the end is killed by its group
            runner = subprocess.Popen(
                [*inside(container, env), *entrypoint],
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        url = f"http://127.0.0.1:{port}"
        wait_ready(runner, url, log)
        report.ready_s = time.perf_counter() - started
        server = server_process(runner.pid, entrypoint)
        report.server_uid = uid_of(server)
        health = config["Healthcheck"]["Test"]
        assert health[0] == "CMD", health
        probe = subprocess.run([*inside(container, env), *health[1:]], capture_output=True)
        report.healthcheck_rc = probe.returncode
        predict_both(url, f"127.0.0.1:{grpc_port}", report)
        os.kill(server, getattr(signal, config["StopSignal"]))
        stopped = time.perf_counter()
        try:
            runner.wait(STOP_TIMEOUT_S)
            report.stop_s = time.perf_counter() - stopped
        except subprocess.TimeoutExpired:
            pass
        report.drained = "Finished server process" in log.read_text()
    finally:
        if runner is not None and runner.poll() is None:
            os.killpg(runner.pid, signal.SIGKILL)
            runner.wait()
        subprocess.run(["buildah", "rm", container], capture_output=True)


def table(r: Report, tag: str) -> str:
    base = "reused" if r.base_s is None else f"{r.base_s:.0f} s"
    stopped = "never" if r.stop_s is None else f"in {r.stop_s:.1f} s"
    health = "passes" if r.healthcheck_rc == 0 else f"exit {r.healthcheck_rc}"
    rows = [
        ("Debian base (mmdebstrap + buildah import)", f"{base}, {r.base_size}"),
        ("torch index (pip download + PEP 503 index)", f"{r.torch_index_s:.0f} s"),
        ("`make image` (buildah, no layer cache)", f"{r.build_s:.0f} s"),
        (f"image `{tag}`", f"{r.image_size} (of which /opt/venv {r.venv_mib:.0f} MiB)"),
        ("Python in the image", r.python),
        ("`pop serve` start to `/readyz` 200", f"{r.ready_s:.1f} s"),
        ("server's uid", str(r.server_uid)),
        ("image's HEALTHCHECK inside", health),
        ("predicted over HTTP", ", ".join(r.http_models)),
        ("predicted over gRPC", ", ".join(r.grpc_models)),
        ("stop signal", f"{'drained' if r.drained else 'NOT drained'}, exited {stopped}"),
    ]
    return "\n".join(["| step | result |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tag", default="localhost/pop-prediction-service:check")
    parser.add_argument("--reuse-base", action="store_true", help=f"keep {BASE_TAG} if it exists")
    parser.add_argument(
        "--work", type=Path, default=None, help="scratch folder (default: a temporary one)"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the figures here too")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="pop-image-") as scratch:
        work = args.work or Path(scratch)
        work.mkdir(parents=True, exist_ok=True)
        report = Report()
        ok = False
        try:
            new_base = not (args.reuse_base and image_exists(BASE_TAG))
            # the last check's images, replaced: not left dangling
            for old in (args.tag, BASE_TAG) if new_base else (args.tag,):
                if image_exists(old):
                    run(["buildah", "rmi", old])
            if new_base:
                report.base_s = make_base(work)
            report.base_size = image_size(BASE_TAG)
            started = time.perf_counter()
            torch_index(work / "torch-index")
            report.torch_index_s = time.perf_counter() - started
            started = time.perf_counter()
            build(args.tag, work / "torch-index", pip_settings(), work / "build.log")
            report.build_s = time.perf_counter() - started
            report.image_size = image_size(args.tag)
            serve_and_predict(args.tag, work, report)
            ok = report.server_uid not in (-1, 0) and report.healthcheck_rc == 0
            ok = ok and report.stop_s is not None and report.drained
        finally:
            print(table(report, args.tag))
            if args.json is not None:
                args.json.write_text(json.dumps(asdict(report), indent=2) + "\n")
    print("ok" if ok else "FAILED", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
