"""deploy/ checked offline: the Kubernetes manifests against the official schemas (strict,
so an unknown or misspelt field fails), the kustomizations' references, the Dockerfile
against the rules that matter (a rule check written here, not hadolint), the compose file,
and every environment variable they set against ``pop.service.ops.settings.env_names()``.

Validator: ``kubernetes-validate`` (dev extra), which bundles the JSON schemas of the
Kubernetes OpenAPI per release and validates with ``jsonschema``; no network, no cluster.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from pop.service.ops.settings import Settings, env_names
from pop.service.process import GRACE_S
from tests.helpers.paths import REPO

ROOT = REPO
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
# the oldest release the manifests need (preStop sleep: beta, on by default, in 1.30), and the
# newest the validator knows
K8S_VERSIONS = ("1.30.0", "1.37.0")
K8S_VERSION = K8S_VERSIONS[0]
HTTP_PORT, GRPC_PORT = Settings().port, Settings().grpc_port
PROBE_PORT = 8081  # the image's POP_PROBE_PORT (no default: the server has none unless set)
# environment variables the manifests set that are no setting yet, with the issue that adds them
PENDING: dict[str, str] = {}
KUSTOMIZATION = "kustomization.yaml"


def k8s_files() -> list[Path]:
    return sorted(p for p in K8S.rglob("*.yaml") if p.name != KUSTOMIZATION)


def docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def resources(kustomization_dir: Path) -> list[dict]:
    """The objects a kustomization renders (resources only: no patches or generators are
    used, which this test enforces)."""
    k = yaml.safe_load((kustomization_dir / KUSTOMIZATION).read_text())
    assert set(k) <= {"apiVersion", "kind", "resources", "labels"}, set(k)
    out = []
    for ref in k["resources"]:
        target = (kustomization_dir / ref).resolve()
        assert target.exists(), f"{kustomization_dir / KUSTOMIZATION}: {ref} does not exist"
        out += resources(target) if target.is_dir() else docs(target)
    return out


def overlays() -> list[Path]:
    return sorted(p for p in (K8S / "overlays").iterdir() if (p / KUSTOMIZATION).is_file())


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_every_manifest_conforms_to_the_kubernetes_schemas(version: str) -> None:
    import kubernetes_validate

    files = k8s_files()
    assert len(files) >= 9
    kinds = set()
    for path in files:
        for doc in docs(path):
            kinds.add(doc["kind"])
            try:
                kubernetes_validate.validate(doc, version, strict=True)
            except kubernetes_validate.ValidationError as e:
                pytest.fail(f"{path.relative_to(ROOT)}: {e.message} at {list(e.path)}")
    assert {
        "Deployment",
        "Service",
        "HorizontalPodAutoscaler",
        "PodDisruptionBudget",
        "ConfigMap",
        "Secret",
        "StatefulSet",
    } <= kinds


def test_the_validator_rejects_a_misspelt_field() -> None:
    """Guards the test above: strict validation really checks field names and types."""
    import kubernetes_validate

    deployment = docs(K8S / "base" / "deployment.yaml")[0]
    container = deployment["spec"]["template"]["spec"]["containers"][0]
    container["readinessProbe"]["httpGett"] = container["readinessProbe"].pop("httpGet")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, K8S_VERSION, strict=True)
    container["readinessProbe"]["httpGet"] = container["readinessProbe"].pop("httpGett")
    deployment["spec"]["replicas"] = "two"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, K8S_VERSION, strict=True)


def test_kustomizations_reference_existing_files_and_cover_every_manifest() -> None:
    rendered = {}
    for overlay in overlays():
        objs = resources(overlay)
        names = [(o["kind"], o["metadata"]["name"]) for o in objs]
        assert len(names) == len(set(names)), f"{overlay}: duplicate objects"
        rendered[overlay.name] = {(o["kind"], o["metadata"]["name"]): o for o in objs}
    assert set(rendered) == {"in-cluster-redis", "external-redis"}
    assert ("StatefulSet", "pop-redis") in rendered["in-cluster-redis"]
    assert ("StatefulSet", "pop-redis") not in rendered["external-redis"]
    listed: set[Path] = set()
    for k in K8S.rglob(KUSTOMIZATION):
        for ref in yaml.safe_load(k.read_text())["resources"]:
            listed.add((k.parent / ref).resolve())
    assert set(k8s_files()) <= listed, "a manifest no kustomization lists"
    for objs in rendered.values():
        # every Secret and ConfigMap the Deployment needs is rendered, unless optional
        pod = objs[("Deployment", "pop")]["spec"]["template"]["spec"]
        for container in pod["containers"]:
            for src in container.get("envFrom", []):
                assert ("ConfigMap", src["configMapRef"]["name"]) in objs
            for env in container.get("env", []):
                ref = env.get("valueFrom", {}).get("secretKeyRef")
                if ref and not ref.get("optional"):
                    secret = objs[("Secret", ref["name"])]
                    assert ref["key"] in secret["stringData"]
        redis_url = objs[("Secret", "pop-redis")]["stringData"]["url"]
        assert redis_url.startswith(("redis://", "rediss://"))
    in_cluster = rendered["in-cluster-redis"]
    redis_port = in_cluster[("Service", "pop-redis")]["spec"]["ports"][0]["port"]
    assert in_cluster[("Secret", "pop-redis")]["stringData"]["url"] == (
        f"redis://pop-redis:{redis_port}/0"
    )


@pytest.mark.skipif(not shutil.which("kubectl"), reason="kubectl (its kustomize) not on PATH")
@pytest.mark.parametrize("overlay", ["in-cluster-redis", "external-redis"])
def test_kubectl_kustomize_renders_each_overlay_to_valid_objects(overlay: str) -> None:
    """The real kustomize (``kubectl kustomize``, offline) renders the objects the resolver
    above expects, and what it renders (labels added) still conforms."""
    import kubernetes_validate

    out = subprocess.run(
        ["kubectl", "kustomize", str(K8S / "overlays" / overlay)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    rendered = [d for d in yaml.safe_load_all(out) if d]
    key = {(o["kind"], o["metadata"]["name"]) for o in rendered}
    assert key == {
        (o["kind"], o["metadata"]["name"]) for o in resources(K8S / "overlays" / overlay)
    }
    for doc in rendered:
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
        if doc["metadata"]["name"] == "pop":
            assert doc["metadata"]["labels"]["app.kubernetes.io/part-of"] == "pop"


def deployment() -> dict:
    return docs(K8S / "base" / "deployment.yaml")[0]


def test_deployment_probes_ports_resources_and_shutdown() -> None:
    d = deployment()
    pod = d["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": HTTP_PORT, "grpc": GRPC_PORT, "probe": PROBE_PORT}
    # every probe on the plain probe port, which answers whatever the TLS settings
    # (issue 31, finding 5; tests/service/ops/test_tls.py runs them against TLS)
    assert c["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "probe"}
    assert c["livenessProbe"]["httpGet"] == {"path": "/livez", "port": "probe"}
    assert c["startupProbe"]["httpGet"] == {"path": "/readyz", "port": "probe"}
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind])
    # SIGTERM: the pod gets longer than the preStop pause plus the server's drain
    pre_stop = c["lifecycle"]["preStop"]["sleep"]["seconds"]
    assert pod["terminationGracePeriodSeconds"] > pre_stop + GRACE_S
    assert pod["securityContext"]["runAsNonRoot"] is True
    # the selector of every object that targets the pods matches their labels
    labels = d["spec"]["template"]["metadata"]["labels"]
    assert d["spec"]["selector"]["matchLabels"].items() <= labels.items()
    service = docs(K8S / "base" / "service.yaml")[0]
    assert service["spec"]["selector"].items() <= labels.items()
    assert {p["targetPort"] for p in service["spec"]["ports"]} == {"http", "grpc"}
    pdb = docs(K8S / "base" / "pdb.yaml")[0]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    hpa = docs(K8S / "base" / "hpa.yaml")[0]
    assert hpa["spec"]["scaleTargetRef"]["name"] == d["metadata"]["name"]
    assert hpa["spec"]["minReplicas"] >= 2  # the PDB then leaves one pod up in a drain


def settings_env(env: dict[str, str]) -> None:
    """Every variable is a setting (or pending) and the values parse as Settings."""
    names = set(env_names().values())
    unknown = {k for k in env if k not in names and k not in PENDING}
    assert not unknown, f"not settings (pop.service.ops.settings.env_names()): {sorted(unknown)}"
    Settings.from_env({k: v for k, v in env.items() if k in names})


def test_manifest_and_compose_env_names_are_real_settings() -> None:
    configmap = docs(K8S / "base" / "configmap.yaml")[0]["data"]
    assert int(configmap["POP_PORT"]) == HTTP_PORT
    assert int(configmap["POP_GRPC_PORT"]) == GRPC_PORT
    assert int(configmap["POP_PROBE_PORT"]) == PROBE_PORT == int(dockerfile_env()["POP_PROBE_PORT"])
    assert configmap["POP_HOST"] == "0.0.0.0"
    settings_env(configmap)
    (c,) = deployment()["spec"]["template"]["spec"]["containers"]
    settings_env({e["name"]: e.get("value", "redis://x:6379/0") for e in c["env"]})
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    settings_env(compose["services"]["pop"]["environment"])
    for key in dockerfile_env():
        assert key in set(env_names().values()) or not key.startswith("POP_"), key
    settings_env({k: v for k, v in dockerfile_env().items() if k.startswith("POP_")})


def test_compose_runs_the_service_with_redis() -> None:
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"pop", "redis"}
    pop = services["pop"]
    env = pop["environment"]
    assert env["REDIS_URL"] == "redis://redis:6379/0"
    assert {p.split(":")[-1] for p in pop["ports"]} == {str(HTTP_PORT), str(GRPC_PORT)}
    assert int(env["POP_PORT"]) == HTTP_PORT and int(env["POP_GRPC_PORT"]) == GRPC_PORT
    assert pop["depends_on"]["redis"]["condition"] == "service_healthy"
    assert (DEPLOY / pop["build"]["context"] / pop["build"]["dockerfile"]).resolve() == (
        DEPLOY / "Dockerfile"
    )
    grace = int(pop["stop_grace_period"].removesuffix("s"))
    assert grace > GRACE_S


# -- the Dockerfile: a rule check (hadolint is not installable offline) ----------------------


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    text = (DEPLOY / "Dockerfile").read_text()
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    joined = re.sub(r"\\\n", " ", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def dockerfile_env() -> dict[str, str]:
    env = {}
    for word, rest in instructions():
        if word == "ENV":
            env.update(dict(re.findall(r"(\w+)=(\S+)", rest)))
    return env


def test_dockerfile_rules() -> None:
    ins = instructions()
    known = {
        "FROM",
        "ARG",
        "ENV",
        "RUN",
        "WORKDIR",
        "COPY",
        "USER",
        "EXPOSE",
        "HEALTHCHECK",
        "STOPSIGNAL",
        "ENTRYPOINT",
        "CMD",
        "LABEL",
    }
    assert {w for w, _ in ins} <= known
    stages = [rest for w, rest in ins if w == "FROM"]
    assert len(stages) >= 2, "multi-stage"
    assert all(re.search(r" AS \w+$", s, re.I) for s in stages), "every stage named"
    runtime = ins[max(i for i, (w, _) in enumerate(ins) if w == "FROM") :]
    # the final stage copies the environment from the build stage and installs nothing
    assert any(w == "COPY" and rest.startswith("--from=build") for w, rest in runtime)
    assert not any(w == "RUN" and "pip install" in rest for w, rest in runtime)
    # non-root: a numeric USER other than 0 before the entrypoint
    users = [rest for w, rest in runtime if w == "USER"]
    assert users and users[-1].split(":")[0] not in ("0", "root")
    exposed = {p for w, rest in runtime if w == "EXPOSE" for p in rest.split()}
    assert exposed == {str(HTTP_PORT), str(GRPC_PORT)}
    (health,) = [rest for w, rest in runtime if w == "HEALTHCHECK"]
    assert "/readyz" in health and "--start-period" in health
    assert "POP_PROBE_PORT" in health and "http://" in health  # plain, whatever the TLS
    entry = " ".join(rest for w, rest in runtime if w in ("ENTRYPOINT", "CMD"))
    assert '"pop"' in entry and '"serve"' in entry
    # torch: pinned as in pyproject, from the CPU index, before the package's other deps
    runs = [rest for w, rest in ins if w == "RUN"]
    torch_runs = [i for i, r in enumerate(runs) if "torch==" in r]
    assert torch_runs, "torch installed explicitly"
    torch_run = expanded(runs[torch_runs[0]], build_args())
    pin = re.search(r'"torch==([^"]+)"', (ROOT / "pyproject.toml").read_text()).group(1)
    assert f"torch=={pin}" in torch_run
    assert '--index-url "https://download.pytorch.org/whl/cpu"' in torch_run
    # then the lock, then the two distributions without resolving anything again
    lock_run = next(i for i, r in enumerate(runs) if "pip install -r requirements.lock" in r)
    package_run = next(i for i, r in enumerate(runs) if "pip install --no-deps ./clients ." in r)
    assert torch_runs[0] < lock_run < package_run
    assert "pip check" in runs[package_run]
    env = dockerfile_env()
    assert env["POP_HOST"] == "0.0.0.0" and env["POP_TORCH_THREADS"] == "1"
    # hadolint's DL3000/DL3006/DL4006-style basics: absolute WORKDIR, tagged base images
    assert all(rest.startswith("/") for w, rest in ins if w == "WORKDIR")
    images = [expanded(s.split()[0], build_args()) for s in stages]
    assert all(":" in img and not img.endswith(":latest") for img in images), images


def build_args() -> dict[str, str]:
    """Every ARG of the Dockerfile with its default ("" for none)."""
    return {
        name: value
        for w, rest in instructions()
        if w == "ARG"
        for name, _, value in [rest.partition("=")]
    }


def expanded(text: str, args: dict[str, str]) -> str:
    """``text`` with ``${NAME}`` replaced by ``args[NAME]``, as the builder does."""
    return re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], text)


def test_dockerfile_build_args_default_to_the_real_world() -> None:
    """The build arguments bench/image_check.py sets (a local base, a local torch index,
    this machine's PyPI route) default to what the image is built from anywhere else, both
    stages share the base (the runtime runs the venv's interpreter from it), and each
    argument is declared where it is used (an ARG before FROM is seen by FROM only)."""
    ins = instructions()
    args = build_args()
    assert args == {
        "BASE_IMAGE": "python:3.11-slim-bookworm",
        "TORCH_INDEX_URL": "https://download.pytorch.org/whl/cpu",
        "PIP_INDEX_URL": "https://pypi.org/simple",
        "PIP_CERT": "",
    }
    froms = [i for i, (w, _) in enumerate(ins) if w == "FROM"]
    assert ins[: froms[0]] == [("ARG", "BASE_IMAGE=python:3.11-slim-bookworm")]
    assert [ins[i][1] for i in froms] == ["${BASE_IMAGE} AS build", "${BASE_IMAGE} AS runtime"]
    build_stage = ins[froms[0] : froms[1]]
    declared = {rest.partition("=")[0] for w, rest in build_stage if w == "ARG"}
    assert declared == {"TORCH_INDEX_URL", "PIP_INDEX_URL", "PIP_CERT"}
    torch_run = next(rest for w, rest in build_stage if w == "RUN" and "torch==" in rest)
    assert '--index-url "${TORCH_INDEX_URL}"' in torch_run
    # pip reads PIP_INDEX_URL and PIP_CERT from the environment, which ARG sets for RUN; an
    # empty PIP_CERT is ignored (pip drops empty settings), so the default changes nothing
    assert not any(
        "PIP_INDEX_URL" in rest or "PIP_CERT" in rest for w, rest in build_stage if w == "RUN"
    )


def test_dockerignore_keeps_the_context_small_and_sufficient() -> None:
    patterns = {
        ln.strip()
        for ln in (ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    }
    assert {".git", ".venv", "data", "runs"} <= patterns
    copied = [
        src
        for w, rest in instructions()
        if w == "COPY" and "--from" not in rest
        for src in rest.split()[:-1]
    ]
    assert {"pyproject.toml", "requirements.lock", "clients/", "pop/"} <= set(copied)
    for src in copied:
        name = src.rstrip("/")
        assert (ROOT / name).exists(), src
        assert name not in patterns, f"{src} is copied but ignored"
    # the checkpoints travel as package data of pop/model/
    assert not any("checkpoints" in p or p.endswith(".pt") for p in patterns)


def normalised(name: str) -> str:
    """A distribution's name as PEP 503 compares it."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(name: str) -> dict[str, str]:
    """A lock file's ``name==version`` lines, names normalised (PEP 503)."""
    lines = (ROOT / name).read_text().splitlines()
    rows = [ln.split("==") for ln in lines if ln.strip() and not ln.startswith("#")]
    assert all(len(r) == 2 for r in rows), f"{name}: only name==version lines"
    return {normalised(n): v for n, v in rows}


def test_the_lock_pins_every_runtime_dependency_of_both_distributions() -> None:
    """requirements.lock (the image's) pins exact versions, and the dev lock holds it."""
    runtime, dev = pins("requirements.lock"), pins("requirements-dev.lock")
    assert runtime.items() <= dev.items(), "the runtime lock is a part of the dev lock"
    for required in ("torch", "numpy", "fastapi", "grpcio", "protobuf", "httpx", "redis"):
        assert required in runtime, required
    # what the image must not carry: the simulator, the training extras, the test tools
    for extra in ("eclipse-sumo", "matplotlib", "pytest", "selenium"):
        assert extra not in runtime and extra in dev, extra


# -- what the image carries: the build stage's `pip install .`, served from outside the repo --


def dev_only_modules() -> set[str]:
    """The top-level modules that only distributions of the dev lock install (the extras and
    the test tools): what the image, built from requirements.lock, does not have."""
    from importlib.metadata import packages_distributions

    dev_only = set(pins("requirements-dev.lock")) - set(pins("requirements.lock"))
    return {
        module
        for module, dists in packages_distributions().items()
        if {normalised(d) for d in dists} <= dev_only
    }


# the sitecustomize of runtime_only_site: {missing} is the sorted list of modules
MISSING_MODULES = """\
import sys


class Missing:
    MODULES = frozenset({missing!r})

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name.partition(".")[0] in cls.MODULES:
            raise ModuleNotFoundError(f"No module named {{name!r}} (not in the image)", name=name)


sys.meta_path.insert(0, Missing)
"""


def runtime_only_site(path: Path) -> Path:
    """A folder for the front of PYTHONPATH whose ``sitecustomize`` makes every dev-only module
    missing (ModuleNotFoundError, as in the image), so that this interpreter, which has every
    extra, imports what the image's would."""
    path.mkdir()
    text = MISSING_MODULES.format(missing=sorted(dev_only_modules()))
    (path / "sitecustomize.py").write_text(text)
    return path


def test_the_runtime_only_site_hides_the_extras(tmp_path) -> None:
    """Guards the payload test below: the extras are missing, serving's packages are not."""
    import os
    import sys

    assert {"tqdm", "matplotlib", "sumolib", "pytest"} <= dev_only_modules()
    site = runtime_only_site(tmp_path / "runtime-only")
    code = (
        "import torch, fastapi, grpc, redis\n"
        "for m in ('tqdm', 'matplotlib', 'sumolib'):\n"
        "    try:\n"
        "        __import__(m)\n"
        "    except ModuleNotFoundError as e:\n"
        "        print(e.name)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["tqdm", "matplotlib", "sumolib"]


def test_the_image_payload_installs_serves_and_passes_its_healthcheck(tmp_path) -> None:
    """The Dockerfile's COPY sources (filtered as .dockerignore does for caches) build a
    wheel that carries the checkpoints; installed apart from the repository, it serves with
    only the runtime lock's packages (the extras hidden: ``pop serve`` in the image once
    died importing tqdm, a ``train`` extra, for the ``pop`` parser; issue 31, item 1), the
    image's HEALTHCHECK command passes once ready, and SIGTERM ends it within the drain.
    (The stages' pip steps are reproduced here; bench/image_check.py builds and runs the
    real image.)"""
    import json as _json
    import os
    import signal
    import sys
    import time
    import zipfile

    from tests.helpers.processes import free_ports

    context = tmp_path / "context"
    context.mkdir()
    for w, rest in instructions():
        if w == "COPY" and "--from" not in rest:
            for src in rest.split()[:-1]:
                path = ROOT / src.rstrip("/")
                if path.is_dir():
                    shutil.copytree(
                        path, context / path.name, ignore=shutil.ignore_patterns("__pycache__")
                    )
                else:
                    shutil.copy(path, context / path.name)
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(
        pip + ["wheel", "--no-deps", "--no-build-isolation", "./clients", ".", "-w", str(wheels)],
        cwd=context,
        check=True,
        timeout=120,
    )
    server, client = (
        next(wheels.glob(f"{name}-*.whl")) for name in ("pop_prediction_service", "pop_client")
    )
    names = zipfile.ZipFile(server).namelist()
    assert {"pop/model/checkpoints/hivt.pt", "pop/model/checkpoints/pop.pt"} <= set(names)
    assert not any(n.startswith(("pop/client/", "pop/v1/", "pop/__init__")) for n in names)
    assert "pop/v1/prediction_pb2.py" in zipfile.ZipFile(client).namelist()
    for wheel in (server, client):  # the licence travels inside both wheels (issue 31)
        listed = zipfile.ZipFile(wheel).namelist()
        assert {"LICENSE", "NOTICE"} <= {Path(n).name for n in listed if "/licenses/" in n}
    site = tmp_path / "site"
    subprocess.run(
        pip + ["install", "--no-deps", "--target", str(site), str(client), str(server)],
        check=True,
        timeout=120,
    )

    image_env = {k: v for k, v in dockerfile_env().items() if k != "PATH"}
    runtime_only = runtime_only_site(tmp_path / "runtime-only")
    env = {**os.environ, **image_env, "PYTHONPATH": f"{runtime_only}{os.pathsep}{site}"}
    # the HEALTHCHECK reads POP_PROBE_PORT, as in the image
    http, grpc_port, probe = (str(p) for p in free_ports(3))
    env.update(POP_HOST="127.0.0.1", POP_PORT=http, POP_GRPC_PORT=grpc_port, POP_PROBE_PORT=probe)
    env.pop("REDIS_URL", None)
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import pop.model, pop.v1; print(pop.model.__file__, pop.v1.__file__)",
        ],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert all(f.startswith(str(site)) for f in probe.stdout.split()), "served from the repository"
    (health,) = [rest for w, rest in instructions() if w == "HEALTHCHECK"]
    check = _json.loads(health[health.index("CMD") + 3 :].strip())
    assert check[0] == "python"  # the image's venv python; here, this interpreter
    check[0] = sys.executable
    log = (tmp_path / "serve.log").open("w")
    server = subprocess.Popen(
        [sys.executable, "-m", "pop.cli", "serve", "--log-level", "info"],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=log,
    )
    try:
        deadline = time.monotonic() + 90
        while subprocess.run(check, env=env, capture_output=True).returncode != 0:
            assert server.poll() is None, (
                "pop serve exited: " + (tmp_path / "serve.log").read_text()[-2000:]
            )
            assert time.monotonic() < deadline, "the HEALTHCHECK never passed"
            time.sleep(0.5)
        server.send_signal(signal.SIGTERM)
        # uvicorn re-raises the signal once it has shut down: -SIGTERM after a clean drain
        assert server.wait(GRACE_S + 5) in (0, -signal.SIGTERM)
        assert "Finished server process" in (tmp_path / "serve.log").read_text()
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
        log.close()
