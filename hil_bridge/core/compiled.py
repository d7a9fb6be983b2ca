"""Compiled kernels: numba's ``njit`` with an on-disk cache, typed for mypy, imported when first used.

A kernel is plain Python over floats and float64 arrays (``math``, loops, no objects). The same
compiled function serves a node's tick (called from Python once per tick) and the tuner's swarm
kernel (called from compiled code, one particle per thread), so a model or a law is written once.
The first call compiles it (about a second) and caches the machine code in ``__pycache__``; later
processes load it from there, which still takes a fraction of a second. A class that calls a
kernel in its tick therefore calls it once when it is built (a *warm-up*): done in the first tick
instead, that time would be lost from a real-time run's first ticks.

Decorating a function imports nothing: numba (about 0.2 s to import, and as much again to set up
its typing tables) is imported at the first call of any kernel, so a command that only reads a
configuration and resolves its classes never pays for it. Where the cores are built only to be
checked (every ``hil`` command checks them before it starts; ``hil check`` does nothing else), the
warm-ups run under :func:`interpreted`: the kernels' Python source, as numba's
``NUMBA_DISABLE_JIT`` would, and nothing is compiled or loaded. The cores that fly warm up as
before.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import CodeType, ModuleType
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])

prange: Callable[[int], range]
"""``range`` whose iterations a :func:`parallel_kernel` spreads over its threads (numba's
``prange``; importing it imports numba, so only a module of compiled loops imports it)."""

_interpreting = 0
"""Depth of :func:`interpreted` blocks in force."""


class _Kernel:
    """A kernel not yet compiled: the first call imports numba and compiles (or loads) it.

    Each kernel gets a class of its own, whose ``__call__`` becomes the numba dispatcher once the
    kernel is compiled: later calls from Python go to the compiled code without a Python frame in
    between. Compiled code that calls a kernel sees the dispatcher (:attr:`_numba_type_`).
    """

    py_func: Callable[..., Any]
    options: dict[str, bool]
    dispatcher: Any = None

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if _interpreting and self.dispatcher is None:
            return self.py_func(*args, **kwargs)
        return self.compiled()(*args, **kwargs)

    def compiled(self) -> Any:
        """The numba dispatcher (made, and from then on called directly, at the first need)."""
        if self.dispatcher is None:
            dispatcher = _numba().njit(**self.options)(self.py_func)
            self.dispatcher = dispatcher  # on the instance: a dispatcher on a class binds as a method
            type(self).__call__ = staticmethod(dispatcher)  # type: ignore[method-assign]
        return self.dispatcher

    @property
    def _numba_type_(self) -> Any:
        """What compiled code that calls this kernel sees: its dispatcher's type (numba's typeof
        asks any object for this attribute)."""
        return self.compiled()._numba_type_

    def __repr__(self) -> str:
        state = "compiled" if self.dispatcher is not None else "not compiled yet"
        return f"<kernel {self.py_func.__module__}.{self.py_func.__qualname__} ({state})>"


def _lazy(f: Callable[..., Any], options: dict[str, bool]) -> Any:
    cls = type(f"kernel_{f.__name__}", (_Kernel,), {"py_func": staticmethod(f), "options": options,
                                                     "__doc__": f.__doc__, "__module__": f.__module__})
    k = cls()
    k.__wrapped__ = f  # for inspect and help()
    return k


def kernel(f: F) -> F:
    """``f`` compiled (IEEE arithmetic: no fast-math, so results equal across call sites)."""
    return cast(F, _lazy(f, {"cache": True, "nogil": True}))


def parallel_kernel(f: F) -> F:
    """``f`` compiled, its :data:`prange` loops run over ``numba.get_num_threads()`` threads."""
    return cast(F, _lazy(f, {"cache": True, "parallel": True}))


@contextlib.contextmanager
def interpreted() -> Iterator[None]:
    """Kernels not compiled yet run as plain Python inside this block (numba is not imported):
    for building cores to check them, where one call's speed does not matter."""
    global _interpreting
    _interpreting += 1
    try:
        yield
    finally:
        _interpreting -= 1


BLAS_PROBE = "scipy.linalg.cython_blas"
"""What numba imports to learn whether a BLAS is there (``numba.np.arraymath``'s ``_check_blas``,
run when the first kernel is compiled or loaded): all of ``scipy.linalg``, about a third of a
second."""


def _numba() -> Any:
    """numba, imported at the first need, without the BLAS probe: the probe's answer only picks
    how a kernel calling ``np.convolve`` or ``np.correlate`` (none here) forms its inner products.
    Compiling a kernel that needs a BLAS (``@``, ``np.dot``, ``np.linalg``) still imports it
    (numba's ``ensure_blas``), and so does anything that imports ``scipy.linalg`` later.
    Its cache then checks every file a kernel's code comes from (:func:`_watch_sources`)."""
    if "numba" in sys.modules:
        return sys.modules["numba"]
    probe = BLAS_PROBE not in sys.modules
    if probe:
        sys.modules[BLAS_PROBE] = None  # type: ignore[assignment]  # importing it raises ImportError
    try:
        import numba
        import numba.np.arraymath  # where the probe runs (at the first compile, else)
    finally:
        if probe:
            del sys.modules[BLAS_PROBE]
    _watch_sources()
    return numba


def kernel_sources(py_func: Callable[..., Any]) -> list[str]:
    """The source files whose change must recompile the kernel ``py_func``: its own, and those of
    the kernels it calls, by name or as an attribute of a module (``trajectories.helix``), or from
    a closure, transitively, and of the modules holding kernels that it reads attributes from. A
    constant imported by name from another module (``from m import G``) is not traced to ``m``:
    keep such constants in the kernel's module, or in a module of kernels read as ``m.G``."""
    files: dict[str, None] = {}
    seen: set[int] = set()
    todo = [py_func]
    while todo:
        f = todo.pop()
        if id(f) in seen:
            continue
        seen.add(id(f))
        with contextlib.suppress(TypeError):
            files[inspect.getfile(f)] = None
        names = _code_names(f.__code__)
        found = [f.__globals__.get(n) for n in names]
        found += [c.cell_contents for c in f.__closure__ or ()]
        for value in list(found):
            if isinstance(value, ModuleType):
                if getattr(value, "__file__", None) and any(
                        isinstance(v, _Kernel) for v in vars(value).values()):
                    files[str(value.__file__)] = None
                found += [getattr(value, n, None) for n in names]
        todo += [k.py_func for k in found if isinstance(k, _Kernel)]
    return sorted(files)  # the order found follows set iteration, which varies between processes


def _code_names(code: CodeType) -> set[str]:
    """Every global and attribute name ``code`` and the code objects nested in it use."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, CodeType):
            names |= _code_names(const)
    return names


def _watch_sources() -> None:
    """numba's cache checks only the source file of the function it compiled, so a kernel calling
    another module's kernel (the compiled lane calls the model's, the law's and the trajectory's)
    kept its machine code after that module changed. Its locators here stamp a kernel's cache
    with the hash of every file of :func:`kernel_sources`: a change to any of them recompiles it.
    (numba's locator classes and their ``get_source_stamp`` are its own internals: numba is
    pinned, and tests/test_compiled.py checks the behaviour.)"""
    from numba.core import caching

    class Watching:
        deps: tuple[str, ...] = ()

        def get_source_stamp(self) -> Any:
            own = super().get_source_stamp()  # type: ignore[misc]
            digest = hashlib.sha256()
            for path in self.deps:
                with contextlib.suppress(OSError):
                    digest.update(path.encode() + b"\0" + Path(path).read_bytes())
            return own, digest.hexdigest()

        @classmethod
        def from_function(cls, py_func: Callable[..., Any], py_file: str) -> Any:
            self = super().from_function(py_func, py_file)  # type: ignore[misc]
            if self is not None:
                self.deps = tuple(p for p in kernel_sources(py_func) if p != py_file)
            return self

    plain = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator, caching.UserWideCacheLocator)
    impl = caching.CacheImpl
    watching: list[Any] = [type(f"Watching{c.__name__}", (Watching, c), {}) if c in plain else c
                           for c in impl._locator_classes]
    impl._locator_classes = watching


def __getattr__(name: str) -> Any:
    if name == "prange":
        return _numba().prange
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@kernel
def finite_sum(v: Any) -> bool:
    """Whether the left-to-right sum of ``v`` is finite: the nodes' ``math.isfinite(sum(v))``."""
    s = 0.0
    for x in v:
        s += x
    return bool(math.isfinite(s))


def set_threads(n: int) -> int:
    """Use ``n`` threads (at most the machine's) in parallel kernels; returns the number used."""
    numba = _numba()
    limit: int = numba.config.NUMBA_NUM_THREADS  # read from the environment
    used = max(1, min(n, limit))
    numba.set_num_threads(used)
    return used
