"""The inner-loop kernels of `sim.kernel`, compiled ahead of time into a small extension module.

    formation-sim --build-kernel     # once per machine and per version of sim/kernel.py
    formation launch ...             # the sims (and --inproc) then run on it; FORMATION_SIM_KERNEL says otherwise

numba's JIT (`FORMATION_SIM_NUMBA=1`) makes a real-time sim's inner loop ~2x cheaper but loads numba and LLVM
into every sim process: ~164 MB of RSS instead of 27 MB and a second of start-up each, which is why it stays
off for one `formation-sim` per vehicle. The same functions compiled ahead of time by numba's `pycc` are a
plain CPython extension: a sim process then imports it and numpy, not numba, and starts with the kernel ready.
It is still ONE implementation: the module is built from `sim.kernel`'s own functions, and its name carries a
hash of that file (and of the numpy release), so a changed kernel never loads a module built from an older one.

Building needs numba (the `fast` extra) and a C compiler; running needs only numpy. The module goes to
`$FORMATION_KERNEL_DIR`, or `$XDG_CACHE_HOME/zenoh-formation/kernel` (`~/.cache/...`).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.metadata
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

from sim import kernel

# The kernels that Python calls (sim.physics, sim.rate_control, sim.attitude_control, SimAutopilot._advance),
# with their numba signatures: state and parameter vectors are C-contiguous float64 arrays.
_V = "f8[::1]"
EXPORTS = {
    "inner": f"Tuple((i8, f8, f8, f8))({_V}, {_V}, {_V}, {_V}, {_V}, f8, f8, f8, f8, f8, f8, b1, b1, f8, f8, f8, "
             "i8, i8, i8, f8)",
    "plant_step": f"void({_V}, {_V}, f8, f8, f8, f8, f8)",
    "rate_update": f"UniTuple(f8, 4)({_V}, {_V}, f8, f8, f8, f8, f8, f8, f8, b1)",
    "att_update": f"UniTuple(f8, 3)({_V}, f8, f8, f8, f8, f8, f8, f8, f8, f8)",
    "allocate_desaturated": "UniTuple(f8, 4)(f8, f8, f8, f8)",
}


class KernelBuildError(RuntimeError):
    """The module cannot be built here (no numba, no C compiler): a one-line reason."""


def module_name() -> str:
    """`_formation_kernel_<hash>`: the module's identity, a hash of sim/kernel.py's source, of EXPORTS and of the
    numpy release it is built against (its C API: a module built for another numpy may not load)."""
    # From numpy's installed metadata, not an import of numpy: a sim on the plain kernel never loads it (~12 MB).
    numpy_release = ".".join(importlib.metadata.version("numpy").split(".")[:2])
    h = hashlib.sha256(Path(kernel.__file__).read_bytes())
    h.update(repr(sorted(EXPORTS.items())).encode())
    h.update(numpy_release.encode())
    return f"_formation_kernel_{h.hexdigest()[:16]}"


def kernel_dir(env: dict[str, str] | None = None) -> Path:
    env = os.environ if env is None else env
    if env.get("FORMATION_KERNEL_DIR"):
        return Path(env["FORMATION_KERNEL_DIR"])
    cache = Path(env["XDG_CACHE_HOME"]) if env.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return cache / "zenoh-formation" / "kernel"


def module_path(directory: Path) -> Path:
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]  # .cpython-311-x86_64-linux-gnu.so
    return directory / f"{module_name()}{suffix}"


def build(directory: Path) -> Path:
    """Compile the kernels into `directory` (created if needed) and return the module's path. Run in a process of
    its own (`formation-sim --build-kernel`): it rebinds `sim.kernel`'s functions to numba dispatchers to compile
    them, which no sim process should do."""
    try:
        import numba
        from numba.pycc import CC
    except ImportError:
        raise KernelBuildError("building the compiled kernel needs numba: pip install -e '.[fast]'") from None
    made = [d for d in (directory, *directory.parents) if not d.exists()]  # deepest first: what a failure removes
    try:
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise KernelBuildError(f"cannot create {directory}: {exc.strerror or exc}") from None
        return _compile(directory, numba.njit, CC)
    except KernelBuildError:
        for d in made:  # a failed build leaves no empty kernel directory behind (nor anything it had to create)
            try:
                d.rmdir()
            except OSError:
                break  # not empty: someone else's files
        raise


def _compile(directory: Path, njit, CC) -> Path:
    g = vars(kernel)
    originals = {name: g[name] for name in kernel.COMPILE_ORDER}
    # pycc and its compiler checks write scratch files through tempfile: into a directory removed afterwards.
    with tempfile.TemporaryDirectory(prefix="formation-kernel-build-") as scratch:
        saved, tempfile.tempdir = tempfile.tempdir, scratch
        try:
            # Callees first (kernel.COMPILE_ORDER); the exported ones are compiled again from their source below.
            for name in kernel.COMPILE_ORDER:
                g[name] = njit(originals[name])
            cc = CC(module_name())
            cc.output_dir = str(directory)
            cc.verbose = False
            for name, signature in EXPORTS.items():
                cc.export(name, signature)(originals[name])
            cc.compile()
        except Exception as exc:  # distutils / setuptools compiler errors, a missing cc: one line for the user
            # The first line says what failed; numba's advice for conda users after it is left out.
            detail = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(" If using conda")[0]
            raise KernelBuildError(f"compiling the kernel failed (it needs a C compiler and Python's headers): "
                                   f"{detail}") from None
        finally:
            tempfile.tempdir = saved
            g.update(originals)
    path = module_path(directory)
    if not path.exists():
        raise KernelBuildError(f"the compiler wrote no {path.name} in {directory}")
    return path


def load(directory: Path):
    """The compiled module built from this sim/kernel.py, or None when there is none in `directory`."""
    path = module_path(directory)
    if not path.exists():
        return None
    name = module_name()
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    try:
        module = importlib.util.module_from_spec(spec)  # an extension module is opened (dlopen) here
        spec.loader.exec_module(module)
    except Exception as exc:  # a damaged file, a foreign build: say so, and how to mend it, in one line
        detail = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise KernelBuildError(f"the compiled kernel {path} does not load ({detail}): rebuild it with "
                               "`formation-sim --build-kernel`") from None
    sys.modules[name] = module
    return module


def _missing(directory: Path) -> KernelBuildError:
    return KernelBuildError(f"no compiled kernel for this sim/kernel.py in {directory}: build it with "
                            "`formation-sim --build-kernel` (numba and a C compiler needed once)")


def enable(directory: Path | None = None) -> Path:
    """Run `sim.kernel` on the compiled module from `directory` (default `kernel_dir()`); returns its path.
    Raises KernelBuildError with a one-line reason when it is not there. Call it before any vehicle is built: the
    vectors of the vehicles built afterwards are float64 arrays."""
    directory = kernel_dir() if directory is None else directory
    module = load(directory)
    if module is None:
        raise _missing(directory)
    kernel.use_compiled({name: getattr(module, name) for name in EXPORTS}, "aot")
    return module_path(directory)


KERNELS = ("auto", "python", "numba", "aot")


def check(env: dict[str, str] | None = None) -> str:
    """The kernel that FORMATION_SIM_KERNEL asks for, resolved and checked: "auto" (the default) is the compiled
    module when it is built for this sim/kernel.py, plain Python otherwise; "python"; "numba", numba's JIT (as
    FORMATION_SIM_NUMBA=1); "aot", the module, which must be there. The module, when its file is there, is loaded
    (not yet run: `select` does that), so that one which cannot load is an error here; for "python" nothing is.
    A kernel asked for and not available raises KernelBuildError (one line): never a silent fallback."""
    env = os.environ if env is None else env
    want = env.get("FORMATION_SIM_KERNEL", "").strip().lower() or "auto"
    if want not in KERNELS:
        raise KernelBuildError(f"FORMATION_SIM_KERNEL must be one of {', '.join(KERNELS)}, got {want!r}")
    legacy = kernel.numba_wanted(env=env)
    if legacy:  # the older switch: the same as FORMATION_SIM_KERNEL=numba
        if want not in ("auto", "numba"):
            raise KernelBuildError(f"FORMATION_SIM_KERNEL={want} and FORMATION_SIM_NUMBA=1: set one of them")
        want = "numba"
    if kernel.BACKEND == "numba" and want in ("auto", "numba"):  # this process compiled it already
        return "numba"
    if want == "numba":
        if importlib.util.find_spec("numba") is None:
            asked = "FORMATION_SIM_NUMBA=1" if legacy else "FORMATION_SIM_KERNEL=numba"
            raise KernelBuildError(f"{asked} needs numba: pip install -e '.[fast]'")
        return "numba"
    if want == "python":
        return "python"
    directory = kernel_dir(env)
    # Loaded, not just there (a module that cannot load is an error here), and only when it is there: a plain
    # kernel must not pay for numpy.
    built = module_path(directory).exists() and load(directory) is not None
    if want == "aot" and not built:
        raise _missing(directory)
    if want == "auto":
        return "aot" if built else "python"
    return want


def select(env: dict[str, str] | None = None) -> str:
    """Run `sim.kernel` on the kernel that `check` resolves (call it before any vehicle is built); returns it."""
    env = os.environ if env is None else env
    return use(check(env), kernel_dir(env))


def use(backend: str, directory: Path | None = None) -> str:
    """Run `sim.kernel` on `backend` ("python", "numba", "aot" from `directory`), unless it already runs it; returns
    what runs. The one place that switches a process's kernel: `select`, a spawned lockstep worker (the
    coordinator's kernel), `bench.inproc`."""
    if backend == "aot" and kernel.BACKEND != "aot":
        enable(directory)
    elif backend == "numba" and kernel.BACKEND != "numba":
        kernel.enable_numba()
    return kernel.BACKEND
