"""One place that sets how the per-step kernels are compiled.

numba compiles the kernels once per machine (cache=True keeps the machine code beside the
sources). fastmath stays off so that a kernel gives the same bits as its Python reading.
Setting FDIR_NO_JIT=1 runs the kernels as plain Python, for debugging.
"""

import os

import numba

_DISABLED = os.environ.get("FDIR_NO_JIT") == "1"


def njit(function):
    if _DISABLED:
        return function
    return numba.njit(cache=True, nogil=True, error_model="numpy")(function)


# numba.literally compiles the calling kernel for an argument's value: a literal integrator
# sub-step count lets LLVM specialise the loops, which halves the step time.
literally = (lambda value: value) if _DISABLED else numba.literally
