"""The numba decorator of the planner's compiled kernels, and their on-disk cache keyed on every source they use.

numba's ``cache=True`` stores a function's machine code in ``__pycache__`` (``*.nbi`` index, ``*.nbc`` data)
and reuses it while the function's *own* source file is unchanged (the index holds a hash of that file).
Machine code also contains whatever the function called from other modules, compiled in (``generate_path``
of :mod:`~vsplan.planning._kernels` inlines :mod:`~vsplan.planning._joint_limit_kernels` and
:mod:`~vsplan.planning._so3_kernels`) and the module-level constants it read (``TRACK_DAMPING``): edit one of
those modules and numba keeps loading the old code -- silently stale results until the cache files are
deleted (numba's documented limitation: "changes in other files are not detected").

:func:`key_cache_on_sources` closes that hole: each kernel module calls it at its end, naming the modules it
uses; the cache index of every compiled function of that module is then keyed on the SHA-256 of *all* those
source files (its own, its dependencies' and, transitively, theirs). Any edit of any of them makes the index
obsolete and numba compiles afresh (then caches again). ``tests/test_kernel_cache.py`` shows an edited
dependency being picked up by a fresh process and holds every kernel module's declared dependencies to its
imports.

This module imports numba (imported only with the kernels, on the first fast plan) and neither PyBullet nor
MCAP.
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Sequence
from types import ModuleType

from numba import njit
from numba.core.dispatcher import Dispatcher

#: The decorator of every compiled kernel: cached on disk, GIL released, IEEE division (inf/nan on a
#: division by zero, as numpy gives in the reference implementation).
kernel_jit = njit(cache=True, nogil=True, error_model="numpy")


def _source_files(module: ModuleType) -> tuple[str, ...]:
    """The files a kernel module's machine code depends on: its own and its declared dependencies'."""
    return getattr(module, "__kernel_sources__", (inspect.getsourcefile(module),))


def key_cache_on_sources(module: ModuleType, dependencies: Sequence[ModuleType]) -> str:
    """Key the on-disk cache of the compiled functions defined in ``module`` on the sources it depends on.

    Parameters
    ----------
    module : module
        A kernel module (call this at its end: ``key_cache_on_sources(sys.modules[__name__], [...])``).
    dependencies : sequence of module
        Every module whose njit functions or module-level constants ``module``'s kernels use. A dependency
        that itself called this function contributes its own dependencies too.

    Returns
    -------
    str
        The hex SHA-256 digest of the source files, in a fixed order (also stored as
        ``module.__kernel_sources_sha256__``; ``module.__kernel_sources__`` lists the files).
    """
    files = {inspect.getsourcefile(module), __file__}  # this file too: it holds the decorator's options
    for dep in dependencies:
        files.update(_source_files(dep))
    ordered = tuple(sorted(str(f) for f in files))
    h = hashlib.sha256()
    for path in ordered:
        with open(path, "rb") as fh:
            h.update(path.rsplit("/", 1)[-1].encode() + b"\0" + fh.read() + b"\0")
    digest = h.hexdigest()
    module.__kernel_sources__ = ordered
    module.__kernel_sources_sha256__ = digest
    for obj in vars(module).values():
        if isinstance(obj, Dispatcher) and obj.py_func.__module__ == module.__name__:
            # numba compares this stamp with the one stored in the function's index and treats a mismatch as
            # an obsolete cache (numba.core.caching.IndexDataCacheFile). By default it is the hash of the
            # function's own file; here it is the hash of every file the compiled code depends on.
            cache_file = getattr(getattr(obj, "_cache", None), "_cache_file", None)
            if cache_file is None or not hasattr(cache_file, "_source_stamp"):
                raise RuntimeError(  # pragma: no cover - numba's cache internals changed
                    f"cannot key numba's cache of {module.__name__}.{obj.py_func.__name__} on its sources "
                    "(numba's cache internals changed): update vsplan/_numba.py"
                )
            cache_file._source_stamp = ("vsplan-kernel-sources", digest)
    return digest
