"""The FMU's C functions called through ctypes: the logger callback, array and value-reference
pointers, and raw calls where fmpy's wrappers cost more than the call."""

from __future__ import annotations

import ctypes

import numpy as np

# --- running ---------------------------------------------------------------------------------------------

class FMULog:
    """Collects the FMU's log messages (they go into error messages)."""

    def __init__(self):
        self.messages: list[str] = []

    def __call__(self, env, instance, status, category, message):
        text = message.decode("utf-8", "replace") if isinstance(message, bytes) else str(message)
        self.messages.append(text)
        del self.messages[:-20]


def callbacks(log: FMULog):
    from fmpy.fmi2 import (
        calloc,
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
        free,
    )
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(log)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    try:
        from fmpy.logging import addLoggerProxy
        addLoggerProxy(ctypes.byref(cb))
    except Exception:
        pass
    return cb


def ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def vrs(vrs) -> ctypes.Array:
    return (ctypes.c_uint32 * max(1, len(vrs)))(*vrs)


class RawCalls:
    """The FMU's fmi2 functions as ctypes calls with the status checked here: fmpy's wrappers
    (logging hooks, per-call checks) cost more than the work in a small model's call."""

    def __init__(self, fmu):
        self._fmu = fmu

    def __getattr__(self, name):
        f = self._fmu._functions[name]

        def call(*args):
            status = f(*args)
            if status > 1:  # worse than fmi2Warning
                from fmpy.fmi1 import FMICallException
                raise FMICallException(function=name, status=status)
            return status
        setattr(self, name, call)
        return call
