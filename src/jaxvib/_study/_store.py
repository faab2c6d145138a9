"""Chunks of a study on disk: one .npz per finished chunk plus meta.json with a hash of
the settings, so an interrupted study resumes without recomputing finished chunks."""

import hashlib
import json
import os
from pathlib import Path

import jax
import numpy as np


def settings_hash(*parts) -> str:
    """sha256 over the array leaves (dtype, shape, bytes) and the structure of `parts`."""
    h = hashlib.sha256()
    for part in parts:
        leaves, treedef = jax.tree_util.tree_flatten(part)
        h.update(str(treedef).encode())
        for leaf in leaves:
            if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(
                leaf.dtype, jax.dtypes.prng_key
            ):
                leaf = jax.random.key_data(leaf)
            a = np.asarray(leaf)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


class ChunkStore:
    """A directory holding `meta.json` and `chunk_000000.npz`, ... ."""

    def __init__(self, path, digest: str, meta: dict, write: bool = True):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        mfile = self.path / "meta.json"
        meta = dict(meta, hash=digest)
        if mfile.exists():
            old = json.loads(mfile.read_text())
            if old.get("hash") != digest:
                raise ValueError(
                    f"`path={str(path)!r}` holds chunks of a different study (settings hash "
                    f"{old.get('hash', '?')[:12]} != {digest[:12]}): choose a new `path`, or "
                    "delete the folder to start over."
                )
        elif write:
            _atomic_write(mfile, json.dumps(meta, indent=1).encode())

    def _file(self, i: int) -> Path:
        return self.path / f"chunk_{i:06d}.npz"

    def load(self, i: int) -> dict | None:
        f = self._file(i)
        if not f.exists():
            return None
        with np.load(f) as z:
            return {k: z[k] for k in z.files}

    def save(self, i: int, flat: dict) -> None:
        tmp = self._file(i).with_suffix(".tmp.npz")
        np.savez(tmp, **flat)
        os.replace(tmp, self._file(i))


def _atomic_write(f: Path, data: bytes) -> None:
    tmp = f.with_suffix(".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, f)
