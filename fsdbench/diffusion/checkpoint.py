"""Checkpoints that rebuild their model from saved init arguments, with integrity checks."""

from __future__ import annotations

import hashlib
import importlib
import io
import os
from pathlib import Path

from fsdbench.errors import CorruptArtifact, UserError


def class_path(obj) -> str:
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def build_from_path(path: str, init_args: dict):
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)(**init_args)


def save_checkpoint(path: Path, payload: dict) -> None:
    """torch.save to a temporary file, then rename; a sidecar sha256 detects corruption."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    digest = hashlib.sha256(data).hexdigest()
    side = path.with_suffix(path.suffix + ".sha256")
    side_tmp = side.with_name(f".{side.name}.{os.getpid()}.tmp")
    side_tmp.write_text(digest + "\n")
    os.replace(tmp, path)
    os.replace(side_tmp, side)


def load_checkpoint(path: Path) -> dict:
    import torch

    if not path.exists():
        raise UserError(f"checkpoint not found: {path}")
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    side = path.with_suffix(path.suffix + ".sha256")
    if side.exists() and side.read_text().strip() != digest:
        raise CorruptArtifact(f"checkpoint {path} fails its checksum (truncated or modified)")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CorruptArtifact(f"checkpoint {path} is unreadable ({type(exc).__name__})") from None
    if isinstance(payload, dict):
        payload["sha256"] = digest  # the identity of exactly these bytes (results rows cite it)
    return payload
