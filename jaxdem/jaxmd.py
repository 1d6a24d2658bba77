"""jax-md's neighbour lists (``jax_md.partition``, ``jax_md.space``) without the rest of
jax-md.

jax-md's package ``__init__`` imports every module it has: the potentials, the
integrators, ``jax_md.nn`` (e3nn-jax, flax) and ``jax_md.rigid_body``, which compiles
about 120 small programs as it is imported. That took 7-8 s of every process's start
(9.6 s for ``import jax_md`` against 2.0 s for the four modules jaxdem uses, jax's own
import included), the largest part of a short ``jaxdem run`` once its programs are in
the persistent cache. So, unless jax_md is imported already, the package is
registered without running its ``__init__`` and only the modules jaxdem uses are
loaded; the first access to any other name of ``jax_md`` (``jax_md.energy``, ...)
runs the ``__init__`` in place, so code that imports jax_md itself later still gets
the whole package.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys

#: the jax-md modules jaxdem uses, and those they import
USED = ("partition", "space", "util", "dataclasses")


def _register() -> None:
    if "jax_md" in sys.modules:
        return
    spec = importlib.util.find_spec("jax_md")
    pkg = importlib.util.module_from_spec(spec)

    def complete(name):
        if name in USED:
            return importlib.import_module(f"jax_md.{name}")
        del pkg.__getattr__   # the rest of jax-md: run the package's own __init__ now
        spec.loader.exec_module(pkg)
        return getattr(pkg, name)

    pkg.__getattr__ = complete
    sys.modules["jax_md"] = pkg


_register()

from jax_md import partition, space  # noqa: E402

__all__ = ["partition", "space"]
