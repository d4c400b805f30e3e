"""One place that sets how the per-step kernels are compiled.

numba compiles the kernels once per machine and source version (cache=True keeps the machine
code under ~/.cache/fdir/numba/<digest of the sources>/kernels, or under $NUMBA_CACHE_DIR,
wherever the package is installed). fastmath stays off so that a kernel gives the same bits
as its Python reading.
Setting FDIR_NO_JIT=1 runs the kernels as plain Python, for debugging.
"""

import hashlib
import os
from collections import namedtuple
from pathlib import Path

import numba
from numba.core import types
from numba.core.caching import CacheImpl, UserProvidedCacheLocator
from numba.experimental import structref

_DISABLED = os.environ.get("FDIR_NO_JIT") == "1"


def _source_digest() -> str:
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


# numba invalidates a cached kernel when its own file changes, not when a kernel it calls
# does; keying the cache directory on every kernel source makes any change recompile.
numba.config.CACHE_DIR = str(
    Path(os.environ.get("NUMBA_CACHE_DIR") or Path.home() / ".cache" / "fdir" / "numba")
    / _source_digest())


class _PackageCacheLocator(UserProvidedCacheLocator):
    """Caches this package's kernels in one folder of the digest-keyed CACHE_DIR, not in a
    folder named after where the package is installed: the same sources installed elsewhere
    (a wheel, another checkout) load the kernels compiled by the first instead of compiling
    them again. numba still checks each file's content hash against the cache index."""

    @classmethod
    def get_suitable_cache_subpath(cls, py_file):
        return "kernels"

    @classmethod
    def from_function(cls, py_func, py_file):
        if Path(py_file).resolve().parent != _HERE:
            return None
        return super().from_function(py_func, py_file)


_HERE = Path(__file__).resolve().parent
if _PackageCacheLocator not in CacheImpl._locator_classes:
    CacheImpl._locator_classes.insert(0, _PackageCacheLocator)


def njit(function):
    if _DISABLED:
        return function
    return numba.njit(cache=True, nogil=True, error_model="numpy")(function)


def bind(kernel, *args):
    """The compiled entry point of `kernel` for the types of `args`. Calling it skips
    numba's per-call type dispatch, which costs more than the arithmetic for kernels that
    take named tuples of arrays and run once a step from Python (30-40 us against 1-2)."""
    if _DISABLED:
        return kernel
    signature = tuple(numba.typeof(a) for a in args)
    kernel.compile(signature)
    return kernel.overloads[signature].entry_point


class StructType(types.StructRef):
    """The numba type of a `struct`."""

    def preprocess_fields(self, fields):
        # typed by kind, not by value: a literal integer field would make each value a type
        return tuple((name, types.unliteral(kind)) for name, kind in fields)


def struct(type_class, fields):
    """The Python class of a compiled struct of `fields`, of numba type `type_class` (a
    StructType, named <Name>Type; the class is <Name>). A kernel takes the struct as one
    pointer, where numba unboxes a named tuple field by field (about 0.1 us a field, 1.5 us
    for the anomaly parameters) on every call from Python. The struct holds the arrays given,
    not copies; its fields are not readable from Python. Under FDIR_NO_JIT, a named tuple."""
    name = type_class.__name__.removesuffix("Type")
    if _DISABLED:
        return namedtuple(name, fields)
    structref.register(type_class)
    proxy = type(name, (structref.StructRefProxy,), {"__module__": type_class.__module__})
    structref.define_proxy(proxy, type_class, fields)
    return proxy
