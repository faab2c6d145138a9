"""Chunks of a study on disk: one .npz per finished chunk plus meta.json with a hash of
the settings, so an interrupted study resumes without recomputing finished chunks.

Every chunk carries the settings hash and its trial range itself, and is checked on load
(readable, the hash, the range, the expected keys and shapes): a chunk of another study is
refused even when meta.json is gone, and a damaged chunk is recomputed with a warning."""

import hashlib
import json
import os
import warnings
import zipfile
import zlib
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


_HASH, _RANGE = "__settings_hash__", "__trials__"
_READ_ERRORS = (
    OSError,
    ValueError,
    EOFError,
    KeyError,
    RuntimeError,
    NotImplementedError,
    MemoryError,
    zipfile.BadZipFile,
    zlib.error,
)


class StoreWarning(UserWarning):
    """A damaged file in a study folder was set aside and will be recomputed."""


class ChunkStore:
    """A directory holding `meta.json` and `chunk_000000.npz`, ... .

    `spec` maps every key a chunk must hold to the shape of one trial's entry; `load`
    checks each chunk against it and against the settings hash and trial range."""

    def __init__(
        self, path, digest: str, meta: dict, spec: dict | None = None, write: bool = True
    ):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise ValueError(f"`path={str(path)!r}` is a file; give a folder for the chunks.")
        self.path.mkdir(parents=True, exist_ok=True)
        self.digest = digest
        self.spec = spec
        mfile = self.path / "meta.json"
        meta = dict(meta, hash=digest)
        old = None
        if mfile.exists():
            try:
                old = json.loads(mfile.read_text())
                if not isinstance(old, dict) or not isinstance(old.get("hash"), str):
                    raise ValueError("not a JSON object with a 'hash' string")
            except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError too
                warnings.warn(
                    f"{mfile}: unreadable ({e}); rewriting it. Each chunk carries its own "
                    "settings hash, so only chunks of this study will be reused.",
                    StoreWarning,
                    stacklevel=3,
                )
                old = None
        if old is not None and old["hash"] != digest:
            raise ValueError(
                f"`path={str(path)!r}` holds chunks of a different study (settings hash "
                f"{old['hash'][:12]} != {digest[:12]}): choose a new `path`, or "
                "delete the folder to start over."
            )
        if old is None and write:
            _atomic_write(mfile, json.dumps(meta, indent=1).encode())

    def _file(self, i: int) -> Path:
        return self.path / f"chunk_{i:06d}.npz"

    def _set_aside(self, f: Path, why: str) -> None:
        bad = f.with_name(f.name + ".bad")
        os.replace(f, bad)
        warnings.warn(
            f"{f}: {why}; moved to {bad.name} and recomputing this chunk.",
            StoreWarning,
            stacklevel=4,
        )

    def load(self, i: int, start: int | None = None, stop: int | None = None) -> dict | None:
        """Chunk `i` (trials start..stop-1) if it is on disk and valid, else None.

        Raises `ValueError` when the chunk belongs to another study (its settings hash
        differs); warns (`StoreWarning`) and returns None for a damaged chunk."""
        f = self._file(i)
        if not f.exists():
            return None
        try:
            with open(f, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                flat = {k: np.asarray(z[k]) for k in z.files}
        except _READ_ERRORS as e:
            self._set_aside(f, f"unreadable ({type(e).__name__}: {e})")
            return None
        digest = flat.pop(_HASH, None)
        rng = flat.pop(_RANGE, None)
        if digest is None or rng is None:
            self._set_aside(f, "no settings hash or trial range (damaged or an older format)")
            return None
        if str(digest) != self.digest:
            raise ValueError(
                f"{f} belongs to a different study (settings hash {str(digest)[:12]} != "
                f"{self.digest[:12]}): choose a new `path`, or delete the folder to start over."
            )
        if start is not None and [int(q) for q in np.ravel(rng)] != [start, stop]:
            self._set_aside(f, f"holds trials {np.ravel(rng).tolist()}, expected [{start}, {stop}]")
            return None
        if self.spec is not None:
            if set(flat) != set(self.spec):
                missing = sorted(set(self.spec) - set(flat))
                extra = sorted(set(flat) - set(self.spec))
                self._set_aside(f, f"keys differ (missing {missing}, unexpected {extra})")
                return None
            count = None if start is None else stop - start
            for k, shape in self.spec.items():
                want = (flat[k].shape[:1] if count is None else (count,)) + tuple(shape)
                if flat[k].shape != want:
                    self._set_aside(f, f"`{k}` has shape {flat[k].shape}, expected {want}")
                    return None
        return flat

    def save(self, i: int, flat: dict, start: int | None = None, stop: int | None = None) -> None:
        tmp = self._file(i).with_suffix(".tmp.npz")
        extra = {_HASH: np.asarray(self.digest)}
        if start is not None:
            extra[_RANGE] = np.asarray([start, stop])
        np.savez(tmp, **flat, **extra)
        os.replace(tmp, self._file(i))


def _atomic_write(f: Path, data: bytes) -> None:
    tmp = f.with_suffix(".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, f)
