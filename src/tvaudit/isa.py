"""The numerical instruction level every tvaudit process computes at, pinned before torch, numpy or MKL load.

Float results depend on the vector instructions each library picks at run time, and a bank's training (DAgger
above all) amplifies the last bits into other success rates. Measured on an AVX2 machine (benchmarks/bench_isa.py,
BENCHMARKS.md "One set of bits"), each of these changes bits when its switch moves off the machine's default:
ATen's kernels (ATEN_CPU_CAPABILITY), oneDNN's JIT kernels, which compute torch's GELU (ONEDNN_MAX_CPU_ISA),
numpy's ufunc dispatch (NPY_DISABLE_CPU_FEATURES), OpenBLAS's kernels behind numpy's matrix products
(OPENBLAS_CORETYPE), MKL's matrix products (MKL_CBWR) and glibc's libm variants (FMA or not; MuJoCo computes with
them). MuJoCo and scipy dispatch on nothing else.

Levels (TVAUDIT_ISA):
- "avx2" (default): every switch at AVX2 + FMA (x86-64-v3), the level both machine kinds here share; free where the
  CPU's best is AVX2. MKL honours its AVX2 branch on Intel CPUs only: elsewhere it takes its own vendor path
  (measured: an AMD CPU ignores every MKL_CBWR branch but COMPATIBLE), so its matrix products are one set of bits
  per CPU vendor (and MKL_CBWR is set on Intel only: _INTEL).
- "compatible": "avx2" with MKL's COMPATIBLE branch, the one MKL keeps bitwise across vendors; training steps
  cost 2.2-3x (BENCHMARKS.md).
- "native": nothing pinned, each library at the CPU's best (fastest; bits of that CPU kind only).

A variable the environment already sets is left as it is and recorded; a library loaded before this module pins
nothing of its own, and the record says so (with one warning).
"""

from __future__ import annotations

import os
import platform
import sys
import warnings

from tvaudit.errors import TvauditError, TvauditWarning

VARIABLE = "TVAUDIT_ISA"
DEFAULT = "avx2"
# numpy's AVX-512 dispatch targets, named as the installed numpy names them (read from its metadata: numpy itself
# must not load first). numpy 2.4 groups them as X86_V4 / AVX512_ICL / AVX512_SPR; older numpy names each. A name a
# numpy does not dispatch only costs an ImportWarning (hidden by default; measured on 2.4)
_NUMPY_AVX512 = {
    "grouped": "X86_V4 AVX512_ICL AVX512_SPR",
    "each": "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR",
}


def _numpy_avx512() -> str:
    from importlib import metadata

    try:
        major, minor = (int(p) for p in metadata.version("numpy").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return _NUMPY_AVX512["grouped"]
    return _NUMPY_AVX512["grouped" if (major, minor) >= (2, 4) else "each"]


_AVX2 = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "DNNL_MAX_CPU_ISA": "AVX2",  # oneDNN's name before v2.x
    "NPY_DISABLE_CPU_FEATURES": "",  # _numpy_avx512(), filled in by pin()
    "OPENBLAS_CORETYPE": "Haswell",
}
# MKL's AVX2 branch exists on Intel CPUs only; elsewhere MKL_CBWR=AVX2 keeps MKL's vendor path but switches on its
# reproducibility mode, which changed the quick bank's experts on an AMD CPU (measured): so it is set on Intel only
_INTEL = {"MKL_CBWR": "AVX2"}
LEVELS: dict[str, dict[str, str]] = {
    "avx2": _AVX2,
    "compatible": {**_AVX2, "MKL_CBWR": "COMPATIBLE"},
    "native": {},
}
# which libraries read which variables when they load (a library already loaded has read them)
_READERS = {"torch": ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "MKL_CBWR"),
            "numpy": ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE")}

_state: dict = {}


def cpuinfo(field: str) -> str:
    """The first value of `field` in /proc/cpuinfo ("vendor_id", "flags", "model name"), "" where there is none."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next((line.split(":", 1)[1].strip() for line in fh if line.split(":", 1)[0].strip() == field), "")
    except OSError:
        return ""


def pin() -> None:
    """Set the level's variables in os.environ, once per process (spawned workers and Ray actors inherit them)."""
    if _state:
        return
    level = os.environ.get(VARIABLE, DEFAULT).strip().lower() or DEFAULT
    _state.update(level=level, kept={}, late=[], notes=[])
    if level not in LEVELS:
        _state["error"] = f"{VARIABLE}={level!r} is not a level (choose one of: {', '.join(LEVELS)})"
        return
    wanted = dict(LEVELS[level])
    if "NPY_DISABLE_CPU_FEATURES" in wanted:
        wanted["NPY_DISABLE_CPU_FEATURES"] = _numpy_avx512()
    if level == "avx2" and cpuinfo("vendor_id") == "GenuineIntel":
        wanted.update(_INTEL)
    if wanted and platform.machine() not in ("x86_64", "AMD64"):
        _state["notes"].append(f"{platform.machine()}: levels pin x86-64 libraries only, nothing pinned")
        wanted = {}
    elif wanted and not {"avx2", "fma"} <= set(cpuinfo("flags").split()):
        _state["notes"].append("the CPU lacks AVX2 or FMA: it computes below the level, with other bits")
    _state["pinned"] = wanted
    at_start = dict(os.environ)
    for var, value in wanted.items():
        if var in at_start and at_start[var] != value:
            _state["kept"][var] = at_start[var]
        else:
            os.environ[var] = value
    for lib, variables in _READERS.items():
        # a library already loaded read the variables this call set too late (not those the environment had)
        if lib in sys.modules and any(v in wanted and v not in at_start for v in variables):
            _state["late"].append(lib)
    if _state["late"]:
        libs = " and ".join(_state["late"])
        warnings.warn(f"{libs} loaded before tvaudit: not pinned to the {level!r} instruction level, so results "
                      f"may differ from other machines' bits (import tvaudit first; {VARIABLE}=native computes at "
                      f"the CPU's best on purpose); every record says so", TvauditWarning, stacklevel=3)


def environment() -> dict[str, str]:
    """The variables this process pinned, for workers started outside its environment (Ray's runtime_env)."""
    level()
    return {VARIABLE: _state["level"], **{v: os.environ[v] for v in _state["pinned"] if v in os.environ}}


def level() -> str:
    """The effective level's name: the requested one, or "<level>, not pinned: ..." where something defeated it."""
    pin()
    if "error" in _state:
        raise TvauditError(_state["error"])
    name = _state["level"]
    if _state["late"]:
        return f"{name}, not pinned: {' and '.join(_state['late'])} loaded before tvaudit"
    if _state["kept"]:
        kept = ", ".join(f"{k}={v}" for k, v in sorted(_state["kept"].items()))
        return f"{name}, with {kept} from the environment"
    if _state["notes"]:
        return f"{name}, {_state['notes'][0]}"
    return name


def mkl_path() -> str:
    """Which of MKL's code paths computes the matrix products here: "COMPATIBLE" (the same on every vendor's CPU),
    "Intel <branch>" or "<vendor id>" (MKL's own path for that vendor, whatever MKL_CBWR names)."""
    branch = os.environ.get("MKL_CBWR", "").split(",")[0].upper()
    if branch == "COMPATIBLE":
        return "COMPATIBLE"
    vendor = cpuinfo("vendor_id") or "unknown vendor"
    return f"Intel {branch or 'native'}" if vendor == "GenuineIntel" else vendor
