"""A fit's programs kept across processes, keyed by the problem's structure.

JAX's persistent compilation cache lets a second process skip compiling a program, but
not tracing it to a jaxpr and lowering that to StableHLO: for the separable solve at
128x128 about 0.5 s of a second ``diffshade fit`` process, more than the solve and the
report together. A program made by :func:`exportable` is, once :func:`enable` names a
folder, exported (``jax.export``) on its first call and written there; a later process
on a problem of the same structure reads it back and runs it, its compiled code then
coming from JAX's cache. The commands enable it beside that cache.

The key is everything the program is traced from apart from the arrays' values: the
program, its arguments' structure with every static field (the parameters, the shading
switches, the solver and its settings, the step limit) and each array's shape and
dtype, the versions of JAX, equinox, optimistix and lineax, diffshade's own source,
and the JAX settings that change tracing. Where an argument holds something that cannot
be keyed faithfully (a lambda, an object of a class from outside these packages, whose
code could change between processes), the program is not exported: it runs as an
ordinary jitted function, as it does while no folder is enabled, and as it does under
an outer transformation (``vmap``, ``grad``: an exported call has no rules for them).
Module-level constants read while tracing are keyed as the source has them, not as
changed at run time.

A file holds a header (the key, and the SHA-256 of what follows) and the serialized
program; one that is not whole, not of its key, or does not run is removed and the
program exported anew. Files are written whole or not at all.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import hashlib
import os
import sys
import tempfile
import types
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np

from . import _xla
from ._lru import lookup, while_alive

_FOLDER: Path | None = None
_RUNS: dict[str, Callable] = {}  # key -> the exported program's jitted call, this process
_NOT_EXPORTED: set[str] = set()  # keys whose export failed in this process

# Packages whose classes and functions may appear in a key by name: their code is
# covered by the versions (or, for diffshade, the source) in the key.
_KEYED_PACKAGES = ("diffshade", "optimistix", "lineax", "equinox", "jax", "jaxlib", "numpy")
_CONFIG = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
    "jax_enable_checks",
    "jax_debug_nans",
    "jax_debug_infs",
)
_ENVIRONMENT = ("EQX_ON_ERROR",)  # variables that change how equinox traces


class _Unkeyable(Exception):
    """An argument that a key cannot describe faithfully."""


def enable(folder: str | os.PathLike | None) -> None:
    """Keep exported programs in ``folder`` (created where missing); None: none kept
    (every program an ordinary jitted function)."""
    global _FOLDER
    if folder is None:
        _FOLDER = None
        return
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        _FOLDER = None  # no writable folder: trace every time
        return
    _FOLDER = path


def default_cache() -> Path:
    """Where the commands (and :func:`enable_cache` without a folder) keep their caches:
    ``$DIFFSHADE_CACHE``, else ``diffshade/jax`` under ``$XDG_CACHE_HOME`` (by default
    ``~/.cache``)."""
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "diffshade"
    return Path(os.environ.get("DIFFSHADE_CACHE", base / "jax"))


def use_cache(folder: str | os.PathLike | None = None) -> Path | None:
    """:func:`enable_cache` without its warning: the folder used, or None where it cannot
    be made (nothing changed then)."""
    cache = default_cache() if folder is None else Path(folder)
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    enable(cache / "exported")
    return cache


def enable_cache(folder: str | os.PathLike | None = None) -> Path | None:
    """Keep this process's fits' programs for later processes, as the commands do: JAX's
    persistent compilation cache in ``folder`` (every program, however fast it compiles)
    and, in its ``exported`` subfolder, the fit's programs exported and keyed by the
    problem's structure, so that a later process that calls it too neither traces nor
    compiles them again for a problem of the same structure. ``folder``: default
    ``$DIFFSHADE_CACHE``, else ``~/.cache/diffshade/jax`` (``$XDG_CACHE_HOME`` for
    ``~/.cache``). Call it before the first fit: JAX reads its cache's folder once, at
    its first compilation (a folder set earlier by the caller stays in use for compiled
    code). Returns the folder, or None, with a warning, where it cannot be made (fits
    then trace and compile as without it). The folder is only a cache: delete it at any
    time. Like any compilation cache it is trusted code: keep it where only you write."""
    cache = use_cache(folder)
    if cache is None:
        import warnings  # noqa: PLC0415

        where = default_cache() if folder is None else Path(folder)
        warnings.warn(
            f"diffshade.enable_cache: cannot make the folder {str(where)!r}; fits will trace "
            "and compile their programs in every process",
            stacklevel=2,
        )
    return cache


def folder() -> Path | None:
    """The folder that :func:`enable` named (None while none is)."""
    return _FOLDER


@functools.cache
def _environment() -> str:
    """The versions of the packages traced through, and a digest of diffshade's source."""
    import jaxlib  # noqa: PLC0415
    import lineax  # noqa: PLC0415
    import optimistix  # noqa: PLC0415

    versions = [getattr(m, "__version__", "?") for m in (jax, jaxlib, eqx, optimistix, lineax, np)]
    return "|".join([*versions, source_digest(Path(__file__).parent)])


def source_digest(folder: Path) -> str:
    """A digest of the Python files in ``folder``, their names and contents."""
    digest = hashlib.sha256()
    for path in sorted(folder.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _name_of(obj: Any) -> str:
    """``module.qualname`` of a class or function that can be found again by that name
    in one of :data:`_KEYED_PACKAGES` (so its code is covered by the key)."""
    module = getattr(obj, "__module__", None) or ""
    qualname = getattr(obj, "__qualname__", None) or ""
    if module.split(".")[0] not in _KEYED_PACKAGES or "<" in qualname:
        raise _Unkeyable(f"{module}.{qualname}")
    found = sys.modules.get(module)
    for part in qualname.split("."):
        found = getattr(found, part, None)
    if found is not obj:
        raise _Unkeyable(f"{module}.{qualname}")
    return f"{module}.{qualname}"


@functools.cache
def _fields_of(cls: type) -> tuple[tuple[str, bool], ...]:
    """A dataclass's fields: their names, and whether each is static."""
    return tuple((f.name, bool(f.metadata.get("static", False))) for f in dataclasses.fields(cls))


@functools.cache
def _dtype_name(dtype: Any) -> str:
    return str(dtype)


def describe(x: Any, out: list[str], static: bool = False) -> None:
    """Append to ``out`` a description of ``x`` that two processes give alike exactly
    when they would trace the same program from it: arrays by shape and dtype (their
    values are the program's inputs), except in a static field (where the program holds
    them as constants: by value too), all else by value. Raises :class:`_Unkeyable` for
    what cannot be described so."""
    if eqx.is_array(x):
        weak = bool(getattr(x, "weak_type", False))
        out.append(f"A{tuple(x.shape)}{_dtype_name(x.dtype)}{'w' if weak else ''}")
        if static:
            out.append(hashlib.sha256(np.asarray(x).tobytes()).hexdigest())
    elif isinstance(x, enum.Enum):
        out.append(f"E{_name_of(type(x))}.{x.name}")
    elif x is None or type(x) in (bool, int, float, complex, str, bytes):
        out.append(f"{type(x).__name__}:{x!r}")
    elif isinstance(x, tuple) and hasattr(x, "_fields"):  # a NamedTuple
        out.append(f"N{_name_of(type(x))}(")
        for value in x:
            describe(value, out, static)
        out.append(")")
    elif type(x) in (tuple, list):
        out.append("(" if type(x) is tuple else "[")
        for value in x:
            describe(value, out, static)
        out.append(")")
    elif type(x) is dict:
        out.append("{")
        for k in sorted(x, key=repr):
            describe(k, out, static)
            describe(x[k], out, static)
        out.append("}")
    elif type(x) in (set, frozenset):
        parts = []
        for value in x:
            one: list[str] = []
            describe(value, one, static)
            parts.append(" ".join(one))
        out.append("S{" + ",".join(sorted(parts)) + "}")
    elif dataclasses.is_dataclass(x) and not isinstance(x, type):  # eqx.Module included
        out.append(f"D{_name_of(type(x))}(")
        # The fields' values from the instance's dictionary where they are there (an
        # eqx.Module's attribute lookup is slow, and a key is made on every call).
        values = getattr(x, "__dict__", {})
        for name, field_static in _fields_of(type(x)):
            out.append(name + "=")
            value = values[name] if name in values else getattr(x, name, None)
            describe(value, out, static or field_static)
        out.append(")")
    elif isinstance(x, type | types.FunctionType | types.BuiltinFunctionType):
        out.append(f"F{_name_of(x)}")
    else:
        raise _Unkeyable(type(x).__qualname__)


def _key(program: str, args: tuple) -> str:
    """The key of ``program`` called with ``args``. Module-level constants read while
    tracing (``_engine.SHININESS_SCAN``, ``_separable.NNLS_MAX_COLORS``, ...) are covered
    by the source digest as written, not as changed at run time."""
    described = []
    for arg in args:
        one: list[str] = []
        describe(arg, one)
        described.append(one)
    return _key_of(program, described)


def _key_of(program: str, described: list[list[str]]) -> str:
    """:func:`_key` from each argument's description (:func:`describe`)."""
    parts = [program, _environment(), jax.default_backend()]
    parts += [f"{name}={getattr(jax.config, name)!r}" for name in _CONFIG]
    parts += [f"{name}={os.environ.get(name)!r}" for name in _ENVIRONMENT]
    parts.append("(")  # as ``describe`` writes the tuple of arguments
    for one in described:
        parts += one
    parts.append(")")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


MAX_STRUCTURES = 32  # programs kept per exportable function (each with its compiled code)


class _Static:
    """What a program is traced from of one argument apart from its arrays: the tree's
    structure (with its static fields), which leaves are arrays, and the other leaves;
    hashable, its hash computed once (a key of the argument's jitted program, and of
    its description: :meth:`_Split.described`).

    Two are equal where the structures and the other leaves are equal *and* written
    alike: the tree's text and the leaves' types and ``repr`` too, since values that
    compare equal can trace differently (1, 1.0 and True; 0.0 and -0.0; {2} and {2.0}),
    in a static field as in a leaf. (``eqx.filter_jit`` and ``jax.jit``'s static
    arguments go by equality alone.)"""

    __slots__ = ("treedef", "mask", "others", "written", "hash")

    def __init__(self, treedef: Any, mask: tuple, others: tuple) -> None:
        self.treedef, self.mask, self.others = treedef, mask, others
        self.hash = hash((treedef, mask, others))  # TypeError where a leaf is unhashable
        self.written = (str(treedef), tuple(f"{type(x).__qualname__}:{x!r}" for x in others))

    def __hash__(self) -> int:
        return self.hash

    def __eq__(self, other: object) -> bool:
        return self is other or (
            isinstance(other, _Static)
            and self.hash == other.hash
            and self.mask == other.mask
            and self.written == other.written
            and self.others == other.others
            and self.treedef == other.treedef
        )

    def rebuild(self, arrays: Any) -> Any:
        """The argument with ``arrays`` (an iterator) in its arrays' places."""
        leaves = [next(arrays) if m else x for m, x in zip(self.mask, self.others, strict=True)]
        return jax.tree.unflatten(self.treedef, leaves)


class _Split:
    """One argument split for a program's call: its arrays (the program's inputs) and
    the rest (:class:`_Static`)."""

    __slots__ = ("arrays", "static")

    def __init__(self, arg: Any) -> None:
        leaves, treedef = jax.tree.flatten(arg)
        mask = tuple(eqx.is_array(x) for x in leaves)
        pairs = list(zip(leaves, mask, strict=True))
        self.arrays = [x for x, m in pairs if m]
        self.static = _Static(treedef, mask, tuple(None if m else x for x, m in pairs))

    def described(self, arg: Any) -> list[str]:
        """:func:`describe` of ``arg`` (the argument split), made once per structure and
        arrays' shapes and dtypes (:data:`_DESCRIPTIONS`; a fit's new problem: 0.25 ms a
        description at 128x128); raises :class:`_Unkeyable` as it does."""

        def make() -> list[str] | str:
            one: list[str] = []
            try:
                describe(arg, one)
            except _Unkeyable as e:  # kept as its reason (no traceback, no frames)
                return str(e)
            return one

        avals = tuple(
            (x.shape, _dtype_name(x.dtype), bool(getattr(x, "weak_type", False)))
            for x in self.arrays
        )
        one = lookup(_DESCRIPTIONS, (self.static, avals), make, entries=MAX_STRUCTURES)
        if isinstance(one, str):
            raise _Unkeyable(one)
        return one


# Descriptions (or why there is none) by an argument's structure (:class:`_Static`:
# equal structures and other leaves, written alike) and its arrays' shapes and dtypes,
# which fix what :func:`describe` writes (an array in a static field cannot be hashed,
# so never gets here); ``_lru.lookup``'s entries, the latest MAX_STRUCTURES of them.
_DESCRIPTIONS: dict[tuple, tuple[list[str] | str, int]] = {}


# A fit calls several programs on one problem (the solve, the summary, the scan): each
# module argument's split is kept while the module lives (``_lru.while_alive``: an
# equinox module is frozen, and the fit's are never changed in place; a NumPy array
# among its leaves is kept as it is, so read at its current values).
_SPLITS: dict[tuple, tuple[weakref.ref, _Split]] = {}


def _split(arg: Any) -> _Split:
    if not isinstance(arg, eqx.Module):
        return _Split(arg)
    return while_alive(
        _SPLITS,
        arg,
        None,
        lambda: _Split(arg),
        lambda split: not any(isinstance(x, jax.core.Tracer) for x in split.arrays),
    )


def _split_all(args: tuple) -> tuple | None:
    """The arguments' splits, their arrays and the rest; None where the call goes
    through ``eqx.filter_jit`` (a leaf that cannot be hashed, or under a
    transformation)."""
    try:
        splits = [_split(arg) for arg in args]
    except TypeError:
        return None
    arrays = [x for s in splits for x in s.arrays]
    if any(isinstance(x, jax.core.Tracer) for x in arrays):
        return None
    return splits, arrays, tuple(s.static for s in splits)


def _flat(fn: Callable, statics: tuple[_Static, ...]) -> Callable:
    """``fn`` on its arguments' arrays, in order (the rest from ``statics``), named as
    ``fn`` (JAX's logs and compile events name a program by its function)."""

    def flat(*arrays: Any) -> Any:
        it = iter(arrays)
        return fn(*(static.rebuild(it) for static in statics))

    flat.__name__ = flat.__qualname__ = fn.__name__
    return flat


def exportable(fn: Callable) -> Callable:
    """``fn`` jitted (arrays traced, all else static), and exported by its key while a
    folder is enabled. ``fn`` takes its arguments by position and
    returns arrays in tuples, lists, dicts or NamedTuples registered with ``jax.export``
    (see :func:`register`).

    A call splits its arguments into arrays and the rest (a module argument's split is
    kept while it lives: :func:`_split`) and runs the program jitted for that rest on
    the arrays, dispatched asynchronously: at 128x128, for a fit's new problem, the
    separable solve and the summary each about 0.16 ms sooner than through
    ``eqx.filter_jit``, which partitions, flattens and hashes the whole problem on
    every call. With a folder enabled, the key's description of an argument is made
    once per structure (:meth:`_Split.described`), not once per call. Under an outer
    transformation (``vmap``, ``grad``), and where a leaf cannot be hashed, the call
    goes through ``eqx.filter_jit``."""
    return _program(fn, export=True)


def compiled(fn: Callable) -> Callable:
    """``fn`` jitted as :func:`exportable` jits it (arrays traced, all else static,
    compiled with ``_xla.FIT_OPTIONS``), but never exported: for a program whose
    results ``jax.export`` cannot serialize (the ray cast's fragments)."""
    return _program(fn, export=False)


def _program(fn: Callable, export: bool) -> Callable:
    """:func:`exportable` (``export``) or :func:`compiled`."""
    jitted = eqx.filter_jit(fn)
    program = f"{fn.__module__}.{fn.__qualname__}"
    # The rest of the arguments -> the program (``_lru.lookup``'s entries), for the
    # latest MAX_STRUCTURES of them.
    runs: dict[tuple[_Static, ...], tuple[Callable, int]] = {}

    @functools.wraps(fn)
    def call(*args: Any) -> Any:
        parts = _split_all(args)
        if parts is None:  # eqx.filter_jit says what cannot be hashed; exported calls
            return jitted(*args)  # do not batch under an outer transform
        splits, arrays, statics = parts
        if export and _FOLDER is not None:
            try:
                key = _key_of(program, [s.described(a) for s, a in zip(splits, args, strict=True)])
            except _Unkeyable:
                key = None
            if key is not None:
                run = _RUNS.get(key)
                if run is None and key not in _NOT_EXPORTED:
                    results = _loaded(key, program, arrays)
                    if results is not None:
                        return results
                    run = _export(key, program, _flat(fn, statics), arrays)
                if run is not None:
                    return run(*arrays)
        # Compiled with ``_xla.FIT_OPTIONS``, once per rest of the arguments.
        make = lambda: _xla.jit(_flat(fn, statics))  # noqa: E731
        return lookup(runs, statics, make, entries=MAX_STRUCTURES)(*arrays)

    call.runs = runs  # type: ignore[attr-defined]
    return call


def _path(key: str, program: str) -> Path:
    assert _FOLDER is not None
    return _FOLDER / f"{program.rsplit('.', 1)[-1].strip('_')}-{key}.jaxexport"


_MAGIC = b"diffshade exported program\n"


def _header(key: str, data: bytes) -> bytes:
    """What a file of ``key`` holding the serialized program ``data`` starts with."""
    return _MAGIC + key.encode() + b"\n" + hashlib.sha256(data).hexdigest().encode()


def _loaded(key: str, program: str, leaves: list) -> Any:
    """The results on ``leaves`` of the program of ``key`` read back (kept in
    :data:`_RUNS` for later calls), or None where there is none to read, or what was
    read is not whole, not of this key, or does not run: that file is removed, to be
    exported anew. (Files start with a header: :data:`_MAGIC`, the key, and the SHA-256
    of the serialized program.)"""
    path = _path(key, program)
    try:
        data = path.read_bytes()
    except OSError:
        return None
    size = len(_header(key, b""))
    header, payload = data[:size], data[size:]
    try:
        if header != _header(key, payload):
            raise ValueError("not whole, or not of this key")
        run = _xla.jit(jax.export.deserialize(bytearray(payload)).call)
        first = run(*leaves)
    except Exception:  # noqa: BLE001  (a damaged or foreign file: exported anew)
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    _RUNS[key] = run
    return first


def _export(key: str, program: str, flat: Callable, arrays: list) -> Callable | None:
    """Export ``flat`` (the program on its arguments' arrays) for ``arrays``, write it
    under ``key`` and keep its call; None where ``jax.export`` cannot (the program then
    runs jitted)."""
    try:
        exported = jax.export.export(jax.jit(flat))(*arrays)
        data = exported.serialize()
    except Exception:  # noqa: BLE001  (what jax.export cannot serialize: jitted instead)
        _NOT_EXPORTED.add(key)
        return None
    _write(_path(key, program), _header(key, data) + data)
    run = _RUNS[key] = _xla.jit(exported.call)
    return run


def _write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all (a temporary file renamed into
    place: a process reading it never sees part of it)."""
    try:
        fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    except OSError:
        return  # a folder that cannot be written: the program is not kept
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(temporary, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(temporary)


def register(cls: type) -> type:
    """Let a NamedTuple be a result of an exported program (``jax.export`` serializes
    the trees of results; it knows tuples, lists and dicts)."""
    name = f"{cls.__module__}.{cls.__qualname__}"
    jax.export.register_namedtuple_serialization(cls, serialized_name=name)
    return cls
