"""Loading compiled numba kernels from their on-disk cache before the first frame, not during it.

numba loads a cached kernel at its first call: the 19 that `centreline` touches cost ~0.25 s spread over
the first frames of every fresh process (a calibrator worker pays it in each run). `load_cached(prefix)`
loads, for every kernel of the imported modules under `prefix`, the specialisations cached for this CPU,
where the caller chooses (a stage's start, beside the world's build). It reads numba's cache index
(numba.core.caching: not public API); where that fails, kernels load lazily as before. Nothing is
compiled that the cache does not hold.
"""

from __future__ import annotations

import sys

from numba.core.registry import CPUDispatcher


def load_cached(prefix: str) -> int:
    """Load the cached specialisations of the kernels in the imported modules named `prefix`...; returns
    how many were loaded."""
    loaded = 0
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith(prefix):
            continue
        for obj in list(vars(module).values()):
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                loaded += _load(obj)
    return loaded


def _load(kernel: CPUDispatcher) -> int:
    try:
        magic = kernel.targetctx.codegen().magic_tuple()  # this CPU's: another's entries are not ours
        signatures = [key[0] for key in kernel._cache._cache_file._load_index() if key[1] == magic]
        for sig in signatures:
            if sig not in kernel.overloads:
                kernel.compile(sig)  # found in the cache: loaded, not compiled
        return len(signatures)
    except Exception:  # noqa: BLE001 (an optimisation only: the first call loads it as before)
        return 0
