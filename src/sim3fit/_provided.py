"""Methods of the model's types whose work a higher layer does, looked up here.

``Similarity.to_helmert`` / ``from_helmert`` and ``SimilarityFit.helmert`` are done by
sim3fit.geodesy.helmert, ``SimilarityFit.diagnostics`` and ``SimilarityFitBatch.diagnostics`` by
sim3fit.diagnostics. Each of those modules registers its function here when it is imported, and
``import sim3fit`` imports all of them, so that the value and result types keep their convenient
methods while importing nothing above them (docs/architecture.md: the layers).
"""

from __future__ import annotations

_IMPLEMENTATIONS = {}


def provide(name, function):
    """Register `function` as the implementation of the method `name` ("Class.method")."""
    _IMPLEMENTATIONS[name] = function


def provided(name):
    """The implementation of the method `name`."""
    try:
        return _IMPLEMENTATIONS[name]
    except KeyError:  # only if a module of the package was loaded without the package itself
        raise RuntimeError(f"{name} is done by a module of sim3fit that is not loaded: import sim3fit") from None
