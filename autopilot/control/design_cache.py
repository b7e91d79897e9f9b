"""Linear designs (Riccati solutions), computed once and kept in the solver cache.

python-control takes one to three seconds to import here, and the H-infinity design solves fifty
Riccati equations: every autopilot paid that at start-up for a gain that depends only on the model,
the weights and the code. `cached` keys a design by those (its inputs' bytes, the source of the
modules that compute it, python-control's and SciPy's versions) and stores the arrays exactly
(.npz), so a flight is the same to the bit whether its gain was computed or read. A missing, stale
or unreadable entry is computed again; entries are written whole (a temporary file renamed).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import inspect
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from autopilot.control.codegen import default_cache_dir

LIBRARIES = ("control", "slycot", "scipy", "numpy")  # what a design's numbers come from, besides our code


def key(tag: str, inputs: dict, modules) -> str:
    h = hashlib.sha256(tag.encode())
    for name in sorted(inputs):
        value = np.asarray(inputs[name], dtype=float)
        h.update(f"{name}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    for mod in modules:
        h.update(inspect.getsource(mod).encode())
    for lib in LIBRARIES:
        h.update(f"{lib}={_version(lib)}".encode())
    return h.hexdigest()[:16]


def _version(lib: str) -> str:
    try:
        return importlib.metadata.version(lib)
    except importlib.metadata.PackageNotFoundError:  # python-control falls back on SciPy without slycot
        return "absent"


def cached(tag: str, inputs: dict, compute: Callable[[], dict], modules,
           cache_dir: Path | None = None) -> dict[str, np.ndarray]:
    """compute()'s arrays (a dict of name -> array) for these `inputs`, from the cache when there.
    `modules`: the code that shapes the result (its source is part of the key)."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache_dir / "designs" / f"{tag}-{key(tag, inputs, modules)}.npz"
    try:
        with np.load(path) as stored:
            return {name: stored[name] for name in stored.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):  # not there, or unreadable
        pass
    result = {name: np.asarray(value) for name, value in compute().items()}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".npz")
    except OSError:  # a read-only cache costs the next process the design again, nothing else
        return result
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **result)
        os.replace(tmp, path)
    except OSError:
        Path(tmp).unlink(missing_ok=True)
    return result
