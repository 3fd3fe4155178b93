"""The instruction level (tvaudit.isa): what each level pins, what defeats it and how records and reports say so,
and the bits it holds: the tiny bank of every head against tests/golden/bits.json, at the default level and at
the vendor-neutral one. Each check runs in a fresh interpreter: a level is fixed when a process loads torch."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from bits import check

AVX512_NUMPY = "X86_V4 AVX512_ICL AVX512_SPR"  # numpy 2.4's names of its AVX-512 dispatch targets
PINNED = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES",
          "OPENBLAS_CORETYPE")


def _x86_v3() -> bool:
    try:
        flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    except (OSError, StopIteration):
        return False
    return "avx2" in flags and "fma" in flags


needs_v3 = pytest.mark.skipif(not _x86_v3(), reason="the levels pin x86-64 CPUs with AVX2 and FMA")


def python(code: str, level: str | None = None, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in (*PINNED, "TVAUDIT_ISA")}
    if level is not None:
        base["TVAUDIT_ISA"] = level
    return subprocess.run([sys.executable, "-W", "always", "-c", code], env={**base, **env}, capture_output=True,
                          text=True, timeout=600)


REPORT = ("import json, os; import tvaudit.provenance as p; v = p.package_versions(); "
          "print(json.dumps({'env': {k: os.environ.get(k) for k in %r}, 'isa': v['isa'], 'mkl': v['mkl']}))"
          % (PINNED,))


def _intel() -> bool:
    try:
        return any(line.startswith("vendor_id") and "GenuineIntel" in line for line in open("/proc/cpuinfo"))
    except OSError:
        return False


AVX2 = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "DNNL_MAX_CPU_ISA": "AVX2",
        "NPY_DISABLE_CPU_FEATURES": AVX512_NUMPY, "OPENBLAS_CORETYPE": "Haswell",
        # MKL's AVX2 branch is Intel's only; on another vendor's CPU the variable would only switch on MKL's
        # reproducibility mode, which changes bits there
        "MKL_CBWR": "AVX2" if _intel() else None}


@needs_v3
@pytest.mark.parametrize("level, expected, mkl", [
    ("avx2", AVX2, "Intel AVX2" if _intel() else "AuthenticAMD"),
    ("compatible", {**AVX2, "MKL_CBWR": "COMPATIBLE"}, "COMPATIBLE"),
    ("native", dict.fromkeys(PINNED), "Intel native" if _intel() else "AuthenticAMD"),
    (None, AVX2, "Intel AVX2" if _intel() else "AuthenticAMD"),
])
def test_each_level_sets_its_variables_and_records_itself(level, expected, mkl):
    out = json.loads(python(REPORT, level).stdout)
    assert out["env"] == expected
    assert out["isa"] == (level or "avx2")
    if _intel() or "AuthenticAMD" in open("/proc/cpuinfo").read():
        assert out["mkl"] == mkl


@needs_v3
@needs_v3
def test_numpy_takes_the_level_without_a_warning():
    out = python("import tvaudit, numpy; m = numpy._core._multiarray_umath; "
                 "print(sorted(k for k, v in m.__cpu_features__.items() if v and k in m.__cpu_dispatch__))", "avx2")
    assert out.returncode == 0 and "Warning" not in out.stderr
    assert "X86_V4" not in out.stdout and "AVX512" not in out.stdout  # at most AVX2's targets, whatever the CPU


@needs_v3
def test_torch_computes_at_the_level():
    code = "import tvaudit, torch; print(torch.backends.cpu.get_cpu_capability())"
    assert python(code, "avx2").stdout.split() == ["AVX2"]
    # native: the CPU's own best, whatever that is; the level is what moves it, not the machine
    assert python(code, "native").stdout.split()[0] in ("AVX2", "AVX512")


@needs_v3
def test_spawned_workers_inherit_the_level():
    code = ("import tvaudit, multiprocessing as mp, os\n"
            "with mp.get_context('spawn').Pool(1) as pool:\n"
            "    print(pool.apply(os.getenv, ('ATEN_CPU_CAPABILITY',)), pool.apply(os.getenv, ('MKL_CBWR',)))")
    assert python(code, "compatible").stdout.split() == ["avx2", "COMPATIBLE"]


@needs_v3
def test_torch_loaded_first_is_one_warning_and_a_record_that_says_so():
    out = python("import torch; " + REPORT, "avx2")
    assert out.returncode == 0
    warning = [line for line in out.stderr.splitlines() if "TvauditWarning" in line]
    # torch loads numpy with it
    assert len(warning) == 1 and "torch and numpy loaded before tvaudit: not pinned to the 'avx2'" in warning[0]
    assert json.loads(out.stdout)["isa"] == "avx2, not pinned: torch and numpy loaded before tvaudit"
    # native asks for nothing, so nothing was defeated
    out = python("import torch, numpy; " + REPORT, "native")
    assert "TvauditWarning" not in out.stderr and json.loads(out.stdout)["isa"] == "native"


@needs_v3
def test_a_variable_the_environment_sets_is_kept_and_recorded():
    out = json.loads(python(REPORT, "avx2", OPENBLAS_CORETYPE="Sandybridge").stdout)
    assert out["env"]["OPENBLAS_CORETYPE"] == "Sandybridge" and out["env"]["ATEN_CPU_CAPABILITY"] == "avx2"
    assert out["isa"] == "avx2, with OPENBLAS_CORETYPE=Sandybridge from the environment"


def test_a_bad_level_is_one_line_and_exit_2():
    out = subprocess.run([sys.executable, "-c", "from tvaudit.cli import main; main()", "-h"], capture_output=True,
                         text=True, env={**os.environ, "TVAUDIT_ISA": "avx9"}, timeout=120)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip().splitlines() == [
        "error: TVAUDIT_ISA='avx9' is not a level (choose one of: avx2, compatible, native)"]


def test_the_report_says_when_a_run_mixes_levels():
    from tvaudit.report.tables import _numerics

    one = {"isa_levels": ["avx2"], "packages": {"isa": "avx2", "cpu": "AMD EPYC (x86_64, AVX2)", "mkl": "AuthenticAMD"}}
    assert _numerics(one) == "instruction level avx2 on AMD EPYC (x86_64, AVX2); MKL: AuthenticAMD"
    mixed = {**one, "isa_levels": ["avx2", "native"]}
    assert _numerics(mixed).startswith("MIXED instruction levels: avx2; native.")


TINY_BANKS = """
import json, sys
import tvaudit
from tvaudit.bank import BankConfig, build_bank
from tvaudit.provenance import package_versions
sys.path.insert(0, sys.argv[1])
from bits import weight_digests
out = {head: weight_digests(build_bank(config=BankConfig.tiny(head=head), workers=1).root)
       for head in ("l1", "discrete", "flow")}
print(json.dumps({"digests": out, "packages": package_versions()}))
"""


@needs_v3
@pytest.mark.slow
@pytest.mark.parametrize("level", ["avx2", "compatible"])
def test_tiny_banks_are_the_reference_bits(level, tmp_path):
    """The tiny bank of each head, trained from an empty cache at the level: the committed sha256 of every weight
    file. At "compatible" they hold on every x86-64-v3 CPU; at "avx2", on every CPU whose MKL path has a reference."""
    tests_dir = os.path.dirname(__file__)
    out = subprocess.run([sys.executable, "-c", TINY_BANKS, tests_dir], capture_output=True, text=True, timeout=900,
                         env={**{k: v for k, v in os.environ.items() if k not in PINNED},
                              "TVAUDIT_ISA": level, "TVAUDIT_CACHE": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["packages"]["isa"] == level
    for head, digests in got["digests"].items():
        assert len(digests) == 8  # theta_base, theta_goal, and per skill its adapter, dense expert and task vector
        check(f"tiny bank {head}", digests, got["packages"])
