"""Checkpoint files: weights + configs in a ``.pt`` (loaded with ``weights_only=True``) and a
JSON manifest beside it (config, training data, command, metrics, the ``.pt``'s sha256).

A file whose hash does not match its manifest is refused before torch reads it, so a
corrupted or tampered checkpoint never gets loaded half way.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from pop.model.features import FeatureConfig
from pop.model.network import NetworkConfig, TrajectoryNetwork

SHIPPED_DIR = Path(__file__).parent / "checkpoints"
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used. The message names the file and the reason, and
    the library's own words where there are some (``detail``); ``reason`` alone is what may
    be shown to a client (with the file's name, not its directory)."""

    def __init__(self, path: Path, reason: str, detail: str = "") -> None:
        self.path, self.reason, self.detail = Path(path), reason, detail
        super().__init__(f"{path}: {reason}" + (f" ({detail})" if detail else ""))


@dataclass
class LoadedModel:
    name: str
    network: TrajectoryNetwork
    features: FeatureConfig
    manifest: dict
    path: Path


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def manifest_path(path: Path) -> Path:
    return path.with_suffix(".json")


def save_checkpoint(
    path: Path,
    name: str,
    network: TrajectoryNetwork,
    features: FeatureConfig,
    manifest: dict,
) -> dict:
    """Write ``path`` (.pt) and its manifest atomically; returns the manifest written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "network_config": network.config.to_dict(),
        "feature_config": dict(features.__dict__),
        "weights": {k: v.detach().cpu().clone() for k, v in network.state_dict().items()},
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    full = {
        **manifest,
        "name": name,
        "file": path.name,
        "bytes": path.stat().st_size,
        "sha256": sha256_of(path),
        "network_config": payload["network_config"],
        "feature_config": payload["feature_config"],
    }
    tmp_m = manifest_path(path).with_name(f".{path.stem}.{os.getpid()}.json.tmp")
    tmp_m.write_text(json.dumps(full, indent=1, sort_keys=True) + "\n")
    tmp_m.replace(manifest_path(path))
    return full


def load_checkpoint(path: Path) -> LoadedModel:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "checkpoint file not found")
    mpath = manifest_path(path)
    if not mpath.is_file():
        raise CheckpointError(path, f"manifest {mpath.name} not found beside it")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(mpath, "manifest is not valid JSON", str(e)) from e
    actual = sha256_of(path)
    if actual != manifest.get("sha256"):
        raise CheckpointError(
            path,
            f"sha256 {actual[:12]}… does not match the manifest's "
            f"{str(manifest.get('sha256'))[:12]}… (corrupted or modified file)",
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for damaged archives
        raise CheckpointError(path, "cannot be read as a checkpoint", str(e)) from e
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            path, f"format version {payload.get('format_version')}, expected {FORMAT_VERSION}"
        )
    network = TrajectoryNetwork(NetworkConfig.from_dict(payload["network_config"]))
    try:
        network.load_state_dict(payload["weights"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(path, "weights do not fit the network config", str(e)) from e
    network.eval()
    return LoadedModel(
        name=str(payload["name"]),
        network=network,
        features=FeatureConfig(**payload["feature_config"]),
        manifest=manifest,
        path=path,
    )


def shipped_checkpoint(name: str) -> Path:
    return SHIPPED_DIR / f"{name}.pt"
