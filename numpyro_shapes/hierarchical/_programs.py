"""The cache of compiled programs shared by the hierarchical estimators.

Each estimator builds its jitted program once per settings (sampler settings, prior kind,
population, correction) and finds it here on later calls, so that a study of many populations
in one process compiles each program once.
"""

from __future__ import annotations

#: Compiled programs by key: at most 33, the oldest dropped first (bounded memory).
_RUNNERS: dict = {}


def _cached(key, build):
    """``_RUNNERS[key]``, made by ``build()`` at its first request."""
    if key not in _RUNNERS:
        if len(_RUNNERS) > 32:
            _RUNNERS.pop(next(iter(_RUNNERS)))
        _RUNNERS[key] = build()
    return _RUNNERS[key]
