"""Generated C functions (CasADi's calling convention, compiled by autopilot/control/codegen.py) called
through ctypes on arrays bound once: the EKF's (autopilot/estimation/ekf.py) and the simulator's truth
dynamics (sitl/vehicle/dynamics.py)."""

from __future__ import annotations

import ctypes

import numpy as np

from autopilot.control.codegen import CodegenError


class Bound:
    """A generated function bound to fixed arrays: its argument and result pointers are computed once,
    so a call allocates nothing. The arrays' sizes are checked against the library's sparsities."""

    def __init__(self, lib: ctypes.CDLL, name: str, inputs: list[np.ndarray], outputs: list[np.ndarray]):
        ll, dp = ctypes.c_longlong, ctypes.POINTER(ctypes.c_double)
        for kind, arrays in (("in", inputs), ("out", outputs)):
            count = getattr(lib, f"{name}_n_{kind}")
            count.restype = ll
            if count() != len(arrays):
                raise CodegenError(f"{name}: {count()} {kind}puts in the library, {len(arrays)} bound")
            sparsity = getattr(lib, f"{name}_sparsity_{kind}")
            sparsity.restype, sparsity.argtypes = ctypes.POINTER(ll), [ll]
            for i, a in enumerate(arrays):
                sp = sparsity(i)  # nrow, ncol, 1 when dense
                if (sp[0] * sp[1], sp[2]) != (a.size, 1) or a.dtype != np.float64 or not a.flags.c_contiguous:
                    raise CodegenError(f"{name}: {kind}put {i} is {sp[0]}x{sp[1]}, bound to {a.shape}")
        sizes = [ll() for _ in range(4)]
        getattr(lib, f"{name}_work")(*(ctypes.byref(n) for n in sizes))
        n_arg, n_res, n_iw, n_w = (max(n.value, 1) for n in sizes)
        self._arrays = (inputs, outputs)  # the pointers below point into these
        self._arg = (dp * n_arg)(*(a.ctypes.data_as(dp) for a in inputs))
        self._res = (dp * n_res)(*(a.ctypes.data_as(dp) for a in outputs))
        self._iw, self._w = (ll * n_iw)(), (ctypes.c_double * n_w)()
        self._fn = getattr(lib, name)
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [type(self._arg), type(self._res), type(self._iw), type(self._w), ctypes.c_int]
        self.name = name

    def __call__(self) -> None:
        if self._fn(self._arg, self._res, self._iw, self._w, 0):
            raise RuntimeError(f"{self.name} failed")
