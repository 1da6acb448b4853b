"""``torch.compile`` with an eager fallback: the one wrapper the compiled paths share.

On CPU inductor needs a working C++ compiler; on a machine without one (or where
compilation fails for another backend reason) the same function runs eagerly,
after one warning, instead of the job failing.
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable

import torch
from torch._dynamo.exc import BackendCompilerFailed


def own_code(fn: Callable) -> Callable:
    """``fn`` (a function or a bound method) with a code object of its own.

    Dynamo keeps compiled graphs, and counts recompilations against its limit (8),
    per code object. Without a copy, every instance compiling the same method (one
    rollout per predictor, one loss per training in a process) would share one
    code object, and a process with a few of them would hit the limit.
    """
    method_self = getattr(fn, "__self__", None)
    f = fn.__func__ if method_self is not None else fn
    copy = types.FunctionType(
        f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__
    )
    return types.MethodType(copy, method_self) if method_self is not None else copy


class CompiledOrEager:
    """``fn`` through ``torch.compile(**options)``; ``fn`` itself once compiling failed.

    Args:
        fn: the function (or bound method) to compile.
        what: the option's name, for the warning (``"compile_rollout"``).
        fallback: what the warning says happens instead.
        **options: ``torch.compile``'s keyword arguments.

    Example:
        >>> f = CompiledOrEager(torch.sin, what="demo", fallback="runs eagerly", backend="eager")
        >>> bool(f(torch.zeros(2)).eq(0).all()), f.compiled
        (True, True)
    """

    def __init__(self, fn: Callable, *, what: str, fallback: str, **options) -> None:
        self.eager = fn
        self.what, self.fallback = what, fallback
        # Python functions and methods get a code object of their own (see own_code)
        self._compiled = torch.compile(own_code(fn) if hasattr(fn, "__code__") else fn, **options)
        self.compiled = True
        """False once compilation failed (e.g. no C++ compiler): ``fn`` runs instead."""

    def __call__(self, *args, **kwargs):
        if self.compiled:
            try:
                return self._compiled(*args, **kwargs)
            except BackendCompilerFailed as err:  # inductor's errors, e.g. no C++ compiler
                reason = str(err).strip().splitlines()[0]
                warnings.warn(
                    f"{self.what}: torch.compile failed ({reason}); {self.fallback}",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self.compiled = False
        return self.eager(*args, **kwargs)


__all__ = ["CompiledOrEager", "own_code"]
