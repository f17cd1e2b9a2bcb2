"""The images (no Docker engine here): hadolint on every Dockerfile, the versions they install
against requirements.lock and pyproject, their structure (multi-stage, non-root, HEALTHCHECK,
labels), the .dockerignore, and the HEALTHCHECK probe against a real gRPC health server."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
from conftest import REPO

DOCKERFILES = sorted((REPO / "dockerfiles").glob("*.Dockerfile"))
HADOLINT = REPO / ".venv" / "bin" / "hadolint"
CONFIG = REPO / "dockerfiles" / "hadolint.yaml"


def _lock() -> dict[str, str]:
    pins = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        if "==" in line and not line.startswith("#"):
            name, version = line.strip().split("==")
            pins[name.lower().replace("_", "-")] = version
    return pins


def _args(text: str) -> dict[str, str]:
    """ARG defaults (the last one of each name; stages repeat them)."""
    return {m[0]: m[1].strip('"') for m in re.findall(r"^ARG (\w+)=(\S+)", text, flags=re.M)}


def _instructions(text: str) -> list[tuple[str, str]]:
    """(instruction, arguments) with continuation lines joined and comments dropped."""
    joined = re.sub(r"\\\n", " ", "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#")))
    return [
        (ln.split(None, 1)[0].upper(), ln.split(None, 1)[1] if " " in ln.strip() else "")
        for ln in joined.splitlines()
        if ln.strip()
    ]


def test_all_three_images_exist():
    assert [p.name for p in DOCKERFILES] == ["ascend.Dockerfile", "cpu.Dockerfile", "cuda.Dockerfile"]


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_hadolint_passes(path):
    proc = subprocess.run([str(HADOLINT), "--config", str(CONFIG), str(path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_hadolint_catches_a_bad_dockerfile(tmp_path):
    """The lint is live: a root image with an unpinned pip install and a `latest` base fails it."""
    bad = tmp_path / "bad.Dockerfile"
    bad.write_text("FROM python:latest\nRUN pip install torch\nCMD python\n")
    proc = subprocess.run([str(HADOLINT), "--config", str(CONFIG), str(bad)], capture_output=True, text=True)
    assert proc.returncode != 0
    for rule in ("DL3007", "DL3013", "DL3025"):
        assert rule in proc.stdout, proc.stdout


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_versions_match_the_lock(path):
    import tomllib

    text, lock = path.read_text(), _lock()
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    args = _args(text)
    assert args["TORCH_VERSION"] == lock["torch"]
    assert args["DEEPSPEED_VERSION"] == lock["deepspeed"]
    assert args["LAPLA_VERSION"] == project["version"]
    python = args.get("PYTHON_VERSION") or re.search(r"-py(\d+\.\d+)", args.get("CANN_IMAGE", "")).group(1)
    assert re.match(r">=" + re.escape(python), project["requires-python"]), (python, project["requires-python"])
    if "TORCH_NPU_VERSION" in args:  # torch_npu X.Y.Z[.postN] pairs with torch X.Y.Z
        assert args["TORCH_NPU_VERSION"].split(".post")[0] == lock["torch"]
    runs = " ".join(a for i, a in _instructions(text) if i == "RUN")
    assert "requirements.lock" in runs  # everything else comes pinned from the lock
    for name, version in re.findall(r"\b([A-Za-z][\w.-]*)==([\w.${}]+)", runs):
        name = name.lower().replace("_", "-")
        if version.startswith("${"):
            version = args[version[2:-1]]
        if name in lock:
            assert version == lock[name], (path.name, name, version, lock[name])
        else:
            assert name == "torch-npu", f"{path.name} installs {name}=={version}, which the lock does not pin"


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_structure(path):
    ins = _instructions(path.read_text())
    names = [i for i, _ in ins]
    assert names.count("FROM") >= 2 and any(" AS build" in a for i, a in ins if i == "FROM")  # multi-stage
    final = names[len(names) - 1 - names[::-1].index("FROM") :]
    last = dict(ins[len(names) - len(final) :])
    user = [a for i, a in ins[len(names) - len(final) :] if i == "USER"]
    assert user and user[-1].split(":")[0] not in ("root", "0"), user  # non-root in the final stage
    assert "HEALTHCHECK" in last and "dockerfiles/healthcheck.py" in last["HEALTHCHECK"]
    label = " ".join(a for i, a in ins if i == "LABEL")
    assert 'org.opencontainers.image.version="${LAPLA_VERSION}"' in label
    assert "io.lapla.torch.version" in label and "io.lapla.deepspeed.version" in label
    assert '"serve"' in last["CMD"] and '"0.0.0.0"' in last["CMD"]
    for i, a in ins:  # what the image copies from the context exists
        if i == "COPY" and "--from" not in a:
            src = a.split()[-2]
            assert src == "." or (REPO / src).exists(), src


def test_cuda_prebuilds_deepspeed_ops_and_ascend_pins_the_npu_accelerator():
    cuda = (REPO / "dockerfiles" / "cuda.Dockerfile").read_text()
    assert "FROM nvidia/cuda:${CUDA_VERSION}-runtime-" in cuda and "-devel-" in cuda
    assert "DS_BUILD_FUSED_ADAM=1" in cuda and "--no-build-isolation" in cuda and "ENV " in cuda
    assert re.search(r"^ENV .*DS_ACCELERATOR=cuda", cuda, flags=re.M)
    ascend = (REPO / "dockerfiles" / "ascend.Dockerfile").read_text()
    assert "ascendai/cann:" in ascend and "DS_ACCELERATOR=npu pip install" in ascend
    assert re.search(r"^ENV .*DS_ACCELERATOR=npu", ascend, flags=re.M)
    subprocess.run(["bash", "-n", str(REPO / "dockerfiles" / "ascend-entrypoint.sh")], check=True)


def test_dockerignore_keeps_the_context_small():
    ignored = {
        ln.strip() for ln in (REPO / ".dockerignore").read_text().splitlines() if ln.strip() and not ln.startswith("#")
    }
    assert {".git", ".venv", "data", "models", "mlflow.db", "mlartifacts", ".dvc/cache"} <= ignored
    assert not {"src", "pipeline", "params.yaml", "requirements.lock", "dvc.yaml"} & ignored


@pytest.fixture
def health_server():
    from concurrent import futures

    import grpc
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield port, servicer, health_pb2
    server.stop(grace=None)


def _probe(target: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(REPO / "dockerfiles" / "healthcheck.py"), target],
        capture_output=True,
        text=True,
        timeout=60,
        env={"LAPLA_HEALTH_TIMEOUT_S": "2", "PATH": "/usr/bin:/bin"},
    )


def test_healthcheck_probe(health_server):
    port, servicer, pb = health_server
    servicer.set("", pb.HealthCheckResponse.SERVING)
    ok = _probe(f"127.0.0.1:{port}")
    assert ok.returncode == 0 and "SERVING" in ok.stdout, ok.stderr
    servicer.set("", pb.HealthCheckResponse.NOT_SERVING)
    down = _probe(f"127.0.0.1:{port}")
    assert down.returncode == 1 and "NOT_SERVING" in down.stderr
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    gone = _probe(f"127.0.0.1:{free}")
    assert gone.returncode == 1 and "UNAVAILABLE" in gone.stderr
