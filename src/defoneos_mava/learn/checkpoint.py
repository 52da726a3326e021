"""Checkpoints: any pytree plus a JSON document, in one ``.npz`` file, written atomically.

The file holds every leaf under its key path, a manifest (path, shape, dtype of each leaf and a
SHA-256 over all of them) and the caller's JSON. Writing goes to a temporary file in the same
folder, is flushed to disk, then renamed over the target, so a run killed mid-write leaves the
previous checkpoint intact. Loading checks the digest and every leaf against a template of the
expected structure, and names the file and the first mismatch.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..errors import UserError
from ..fileio import atomic_write

FORMAT = "defoneos-mava-checkpoint/1"


def _flatten(tree: Any) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = arrays[name]
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def tree_digest(tree: Any) -> str:
    """SHA-256 over a pytree's leaves (paths, dtypes, shapes and bytes)."""
    return _digest(_flatten(jax.device_get(tree)))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, data)


def save(path: str | Path, tree: Any, document: dict) -> str:
    """Write ``tree`` and ``document``; return the leaves' digest."""
    arrays = _flatten(jax.device_get(tree))
    digest = _digest(arrays)
    manifest = {
        "format": FORMAT,
        "digest": digest,
        "leaves": {name: {"shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()},
        "document": document,
    }
    buf = io.BytesIO()
    np.savez(buf, __manifest__=np.frombuffer(json.dumps(manifest, sort_keys=True).encode(), np.uint8), **{f"leaf{i}": arrays[k] for i, k in enumerate(sorted(arrays))})
    atomic_write_bytes(Path(path), buf.getvalue())
    return digest


def read_document(path: str | Path) -> dict:
    """The JSON document of a checkpoint (cheap: the leaves are not checked)."""
    return _open(Path(path))[0]["document"]


def leaf_shapes(path: str | Path) -> dict[str, list[int]]:
    """Each leaf's shape, by key path, from the manifest (to build a template for ``load``)."""
    return {name: spec["shape"] for name, spec in _open(Path(path))[0]["leaves"].items()}


def _open(path: Path) -> tuple[dict, Any]:
    if not path.exists():
        raise UserError("checkpoint not found", file=path, fix="check --output, or start without --resume")
    try:
        npz = np.load(path, allow_pickle=False)
        manifest = json.loads(npz["__manifest__"].tobytes().decode())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise UserError(f"checkpoint is unreadable or corrupt ({err.__class__.__name__})", file=path, fix="delete it to fall back to the previous one, or start the run afresh") from None
    if manifest.get("format") != FORMAT:
        raise UserError(f"not a checkpoint of this format (found {manifest.get('format')!r}, want {FORMAT!r})", file=path)
    return manifest, npz


def load(path: str | Path, template: Any) -> tuple[Any, dict]:
    """(tree shaped like ``template``, document). ``template`` gives structure, shapes, dtypes."""
    path = Path(path)
    manifest, npz = _open(path)
    names = sorted(manifest["leaves"])
    try:
        arrays = {name: npz[f"leaf{i}"] for i, name in enumerate(names)}
    except (KeyError, ValueError, zipfile.BadZipFile, OSError) as err:
        raise UserError(f"checkpoint is truncated or corrupt ({err.__class__.__name__})", file=path, fix="delete it to fall back to the previous one") from None
    if _digest(arrays) != manifest["digest"]:
        raise UserError("checkpoint digest does not match its contents (corrupt file)", file=path, fix="delete it to fall back to the previous one")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for key_path, leaf in leaves:
        name = jax.tree_util.keystr(key_path)
        want = np.asarray(leaf) if not hasattr(leaf, "shape") else leaf
        if name not in arrays:
            raise UserError(f"checkpoint has no entry {name} (written by a different configuration)", file=path, fix="resume with the curriculum, preset and seed it was written with")
        got = arrays[name]
        if tuple(got.shape) != tuple(want.shape) or str(got.dtype) != str(want.dtype):
            raise UserError(
                f"checkpoint entry {name} is {got.dtype}{list(got.shape)}, this run expects {want.dtype}{list(want.shape)}",
                file=path,
                fix="resume with the curriculum, preset and seed it was written with",
            )
        out.append(got)
    if len(arrays) != len(out):
        extra = sorted(set(arrays) - {jax.tree_util.keystr(p) for p, _ in leaves})[:3]
        raise UserError(f"checkpoint has entries this run does not expect ({extra})", file=path, fix="resume with the curriculum, preset and seed it was written with")
    return jax.tree_util.tree_unflatten(treedef, out), manifest["document"]
