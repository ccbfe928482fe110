"""Atomic, checksummed array files: every artifact is written to a temporary name, then renamed."""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np

from fsdbench.errors import CorruptArtifact


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_arrays(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays and a JSON metadata record (with the arrays' sha256) atomically as one .npz."""
    meta = dict(meta, sha256=_digest(arrays))
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_arrays(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read a file written by save_arrays; raise CorruptArtifact if it is truncated or altered."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "__meta__"}
            meta = json.loads(bytes(z["__meta__"]).decode())
    except Exception as exc:
        raise CorruptArtifact(f"{path} is unreadable ({type(exc).__name__}: {exc})") from None
    if meta.get("sha256") != _digest(arrays):
        raise CorruptArtifact(f"{path} fails its checksum")
    return arrays, meta


def cached_arrays(path: Path, key: str, build) -> dict[str, np.ndarray]:
    """Derived arrays kept in `path`: read back when the file is intact and holds `key`, else
    `build()` (a dict of arrays), written atomically; a location that cannot be written only costs
    the rebuild next time."""
    import contextlib

    if path.exists():
        with contextlib.suppress(CorruptArtifact):
            arrays, meta = load_arrays(path)
            if meta.get("key") == key:
                return arrays
    arrays = build()
    with contextlib.suppress(OSError):
        save_arrays(path, arrays, {"key": key})
    return arrays


def write_json(path: Path, obj: dict) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=str) + "\n").encode())
