"""The estimator's kernels compiled ahead of time into a CPython extension (``numba.pycc``), so
the daemon runs them without importing numba or LLVM.

Why: numba's JIT (even loading its on-disk cache) maps LLVM into the process, about 110 MB of
the daemon's RSS, and importing it takes most of a start. ``numba.pycc`` compiles the same
kernels (``gateway.estimator.kernels``, the one source) into a shared library that needs only
numpy at run time. The range-only kernels (``gateway.estimator.kernels_range``) are in the
same library under the prefix ``range_`` (their names repeat the main kernels'), so no process
JIT-compiles at its first range reading either (``gateway.estimator.compiled_range``).
``zigloc warm-up`` (run by ``make install`` and the systemd unit's ``ExecStartPre``) builds it
once per machine (a C compiler is needed; about two minutes); :func:`load` finds it and checks
it was built from the current ``kernels.py`` and ``kernels_range.py``, else the kernels are
JIT-compiled as before (``gateway.estimator.compiled`` chooses).

Signatures: every array argument is typed with layout ``A`` (any strides), so callers need not
make their arrays contiguous; shapes and units are as ``kernels`` documents them.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import sysconfig
from pathlib import Path
from types import ModuleType

MODULE = "_zigloc_kernels_aot"
KERNELS_SOURCE = Path(__file__).with_name("kernels.py")
KERNELS_RANGE_SOURCE = Path(__file__).with_name("kernels_range.py")
RANGE_PREFIX = "range_"  # the library's name of kernels_range.<name> is range_<name>

# name -> argument types, in numba's type notation (built in ``_signatures``).
# "A2" = float64 array of 2 dimensions, any layout; "I1", "I2" int64 arrays; "f8", "i8" scalars;
# "T10" the 10-float tuple of path moments; "B1" a bool array, "b1" a bool.
SIGNATURES: dict[str, tuple[str, ...]] = {
    "loglik": ("A2", "A3", "A2", "A2", "A2", "A2", "A1", "A1", "f8"),
    "mean_nis": ("A2", "A3", "A2", "A2", "A2", "A2", "A1", "A1"),
    "prior_sample": ("A2", "A3", "A2"),
    "log_posterior": ("A2", "A2", "A3", "A3", "A2", "A2", "A2", "A2", "A1", "A1", "f8"),
    "laplace_sample": ("A2", "A3", "A3", "A2", "A3", *["A2"] * 4, "A1", "A1", "f8", "i8", "A2"),
    "update_landmarks": ("A2", "A3", "A4", "I1", "A2", "A1", "A1", "f8"),
    "path_moments": ("A2", "f8", "f8", "f8", "f8"),
    "motion_in_frames": ("A2", "T10", "f8"),
    "propagate": ("A2", "A3", "T10", "f8"),
    "condition_on_sighting": ("A2", "A3", "A2", "f8", "f8", "f8", "f8", "f8", "f8"),
    "swarm_move": ("A2", "A2", "A2", "A1", "A2", "A2", "f8", "f8", "f8", "A2"),
    "swarm_best": ("A2", "A1", "A2", "A1"),
    "pose_mixture": ("A1", "A2", "A3", "A1", "A2"),
    "gather_targets": ("A3", "A4", "I1"),
    "consider_sighted": (*["A1"] * 3, "I1", *["A1"] * 4, "B1", "b1"),
    "placement_var": ("A2", "f8", "A1", "A1"),
    "follow_lineage": ("I2", "i8", "i8", "A2", "A3"),
}
# kernels_range's: targets mu (N,K,B,2) "A4", p11/p12/p22/lw (N,K,B) "A3"; readings z, var
# "A1", space "I1" (0 m, 1 log m), kb "A1" (bearing scale), rob "A1" ([kind, a, b, c_max]).
_TARGETS = ("A4", "A3", "A3", "A3", "A3", "A1", "A1", "I1", "A1")  # ... space, kb
RANGE_SIGNATURES: dict[str, tuple[str, ...]] = {
    "loglik": ("A2", *_TARGETS, "A1"),
    "mean_nis": ("A2", *_TARGETS, "f8"),
    "log_posterior": ("A2", "A2", "A3", *_TARGETS, "A1"),
    "laplace_sample": ("A2", "A3", "A3", "A2", *_TARGETS, "A1", "i8", "A2"),
    "update_slots": ("A2", "A3", "A4", "I1", "A1", "A1", "I1", "A1", "A1"),
    "update_ring": ("A2", "A3", "A4", "A2", "f8", "f8", "i8", "f8", "A1", "f8"),
    "condition_on_range": ("A2", "A3", "A2", "f8", "f8", "i8", "f8", "A1", "f8"),
}


def source_hash() -> str:
    """The kernels' source and signatures digest: a library built from another version is
    not used."""
    digest = hashlib.sha256(KERNELS_SOURCE.read_bytes())
    digest.update(KERNELS_RANGE_SOURCE.read_bytes())
    digest.update(repr((sorted(SIGNATURES.items()), sorted(RANGE_SIGNATURES.items()))).encode())
    return digest.hexdigest()[:16]


def candidate_dirs() -> list[Path]:
    """Where the library may be: ``ZIGLOC_KERNELS_DIR``, then beside this module (a writable
    install), then the user's cache (``XDG_CACHE_HOME``, ``~/.cache``)."""
    out = []
    if os.environ.get("ZIGLOC_KERNELS_DIR"):
        out.append(Path(os.environ["ZIGLOC_KERNELS_DIR"]))
    out.append(Path(__file__).parent)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    out.append(Path(cache) / "zigloc")
    return out


def _library(directory: Path) -> Path:
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return directory / f"{MODULE}_{source_hash()}{suffix}"


def load() -> ModuleType | None:
    """The compiled kernels for the current source, or None if none was built."""
    if os.environ.get("ZIGLOC_KERNELS") == "jit":
        return None
    for d in candidate_dirs():
        lib = _library(d)
        if not lib.exists():
            continue
        name = lib.name.split(".")[0]  # the extension's init function is named after it
        loader = importlib.machinery.ExtensionFileLoader(name, str(lib))
        spec = importlib.util.spec_from_file_location(name, lib, loader=loader)
        if spec is None:
            continue
        try:
            mod = importlib.util.module_from_spec(spec)
            loader.exec_module(mod)
        except ImportError:  # a library from another Python or numpy: the JIT instead
            continue
        return mod
    return None


def _signatures(table_of: dict[str, tuple[str, ...]]) -> dict[str, tuple[object, ...]]:
    from numba import types

    f8, i8 = types.float64, types.int64
    table = {
        "f8": f8,
        "i8": i8,
        "T10": types.UniTuple(f8, 10),
        "I1": types.Array(i8, 1, "A"),
        "I2": types.Array(i8, 2, "A"),
        "B1": types.Array(types.boolean, 1, "A"),
        "b1": types.boolean,
        **{f"A{d}": types.Array(f8, d, "A") for d in (1, 2, 3, 4)},
    }
    return {name: tuple(table[a] for a in args) for name, args in table_of.items()}


def build(directory: Path | None = None) -> Path:
    """Compile every kernel of ``SIGNATURES`` into the library, in the first writable
    candidate directory (or ``directory``); returns its path. Needs numba and a C compiler."""
    from numba.pycc import CC

    from gateway.estimator import kernels, kernels_range

    dirs = [directory] if directory is not None else candidate_dirs()
    target = next((d for d in dirs if _writable(d)), None)
    if target is None:
        raise OSError(f"no writable directory for the compiled kernels among {dirs}")
    lib = _library(target)
    cc = CC(lib.name.split(".")[0])
    cc.output_dir = str(target)
    cc.target_cpu = "host"  # built on the board that runs it
    cc.verbose = False
    for module, prefix, table in (
        (kernels, "", SIGNATURES),
        (kernels_range, RANGE_PREFIX, RANGE_SIGNATURES),
    ):
        for name, args in _signatures(table).items():
            dispatcher = getattr(module, name)
            dispatcher.compile(args)  # the return type, as the JIT infers it
            cc.export(prefix + name, dispatcher.overloads[args].signature)(dispatcher.py_func)
    cc.compile()
    built = target / (cc.name + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
    if built != lib:
        built.replace(lib)
    return lib


def _writable(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(d, os.W_OK)
