"""Kernels of a user's model, generated once and kept in a cache folder outside the package.

``load_kernels(spec_or_path, cache_dir=None)`` returns the imported kernel module of a
:class:`codegen.spec.ModelSpec` or of a ``.py`` file defining ``spec() -> ModelSpec``:

- the module lives at ``<cache>/<name>-<key>/<name>_kernels.py`` (Numba's ``cache=True`` files
  go into the ``__pycache__`` beside it), where ``key`` hashes the spec's source (the file's bytes,
  or the SymPy ``srepr`` of every field of a ``ModelSpec``) together with :data:`GENERATOR_VERSION`;
- a module already in the cache is imported without importing SymPy (the spec file is not even
  executed); a miss generates it with ``codegen.generate`` (SymPy) and writes it atomically;
- the cache folder is ``cache_dir`` if given, else ``$RTI_QIH_CACHE_DIR``, else the platform's
  user cache folder: ``$XDG_CACHE_HOME/rti_qih`` (default ``~/.cache/rti_qih``) on Linux and other
  POSIX systems, ``~/Library/Caches/rti_qih`` on macOS, ``%LOCALAPPDATA%\\rti_qih\\Cache`` on Windows.

Nothing is written into the installed package.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

CACHE_ENV = "RTI_QIH_CACHE_DIR"
_HERE = Path(__file__).resolve().parent
#: The files whose text decides what the generator writes; their hash versions the cache.
_GENERATOR_FILES = (_HERE / "generate.py", _HERE / "spec.py", _HERE / "templates" / "rk4_kernels.py.in")
GENERATOR_VERSION = hashlib.sha256(b"".join(p.read_bytes() for p in _GENERATOR_FILES)).hexdigest()[:16]


def default_cache_dir() -> Path:
    """The cache folder when no ``cache_dir`` is given: ``$RTI_QIH_CACHE_DIR`` or the platform's."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base) / "rti_qih" / "Cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "rti_qih"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rti_qih"


def spec_file(path) -> Path:
    """Validate the path of a spec file (an existing ``.py`` file)."""
    p = Path(path).expanduser()
    if p.suffix != ".py" or not p.is_file():
        raise ValueError(f"spec: expected an existing .py file defining spec(), got {str(path)!r}")
    return p.resolve()


def load_spec_file(path):
    """Execute a spec file and return its ``spec()`` (a validated ModelSpec); imports SymPy."""
    from codegen.spec import ModelSpec

    p = spec_file(path)
    module_name = "_rti_qih_spec_" + hashlib.sha256(str(p).encode()).hexdigest()[:12]
    loader_spec = importlib.util.spec_from_file_location(module_name, p)
    module = importlib.util.module_from_spec(loader_spec)
    loader_spec.loader.exec_module(module)
    make = getattr(module, "spec", None)
    if not callable(make):
        raise ValueError(f"spec: {p} defines no function spec() returning a ModelSpec")
    spec = make()
    if not isinstance(spec, ModelSpec):
        raise TypeError(f"spec: {p}: spec() returned {type(spec).__name__}, expected a codegen.spec.ModelSpec")
    spec.validate()
    return spec


def _spec_text(spec) -> str:
    """A canonical text of every field of a ModelSpec (SymPy's srepr for expressions)."""
    import dataclasses

    import sympy as sp

    def canon(value):
        if dataclasses.is_dataclass(value):
            return {f.name: canon(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, dict):
            return [(canon(k), canon(v)) for k, v in value.items()]
        if isinstance(value, (list, tuple)):
            return [canon(v) for v in value]
        if isinstance(value, sp.Basic):
            return sp.srepr(value)
        return repr(value)

    return repr(canon(spec))


def cache_key(spec_or_path) -> tuple[str, str | None]:
    """(key, model name if known without executing the spec) of a ModelSpec or a spec file path."""
    from_file = isinstance(spec_or_path, (str, os.PathLike))
    if from_file:
        text = spec_file(spec_or_path).read_bytes()
        name = None
    else:
        spec_or_path.validate()
        text = _spec_text(spec_or_path).encode()
        name = spec_or_path.name
    return hashlib.sha256(GENERATOR_VERSION.encode() + b"\0" + text).hexdigest()[:20], name


def _is_model_spec(obj) -> bool:
    """Whether obj is a ModelSpec (imports SymPy through codegen.spec: whoever built one has it)."""
    from codegen.spec import ModelSpec

    return isinstance(obj, ModelSpec)


def _import(path: Path, key: str) -> ModuleType:
    module_name = f"_rti_qih_kernels_{path.stem}_{key}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    loader_spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(loader_spec)
    sys.modules[module_name] = module  # Numba's cache locates functions through their module
    try:
        loader_spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[module_name]
        raise
    return module


def load_kernels(spec_or_path, cache_dir=None):
    """(kernel module, ModelSpec or spec file path) of a ModelSpec or a spec file; see the module doc.

    The second item is what :meth:`rti_qih.Model.symbolic_spec` (the C export) needs later."""
    from_file = isinstance(spec_or_path, (str, os.PathLike))
    if not from_file and not _is_model_spec(spec_or_path):
        raise TypeError(f"spec_or_path: expected a codegen.spec.ModelSpec or the path of a .py spec file, "
                        f"got {type(spec_or_path).__name__}")
    root = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    key, name = cache_key(spec_or_path)
    source = spec_file(spec_or_path) if from_file else spec_or_path
    if from_file:  # the name is in the cached folder's name: find it without executing the spec
        hits = sorted(root.glob(f"*-{key}/*_kernels.py")) if root.is_dir() else []
        if hits:
            return _import(hits[0], key), source
    else:
        hit = root / f"{name}-{key}" / f"{name}_kernels.py"
        if hit.is_file():
            return _import(hit, key), source
    from codegen.generate import generate_source

    spec = load_spec_file(source) if from_file else spec_or_path
    folder = root / f"{spec.name}-{key}"
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{spec.name}_kernels.py"
    tmp = folder / f".{target.name}.{os.getpid()}.tmp"
    tmp.write_text(generate_source(spec, source.name if from_file else f"a ModelSpec ({spec.name})"))
    os.replace(tmp, target)  # atomic: a concurrent reader sees the whole module or none
    return _import(target, key), source
