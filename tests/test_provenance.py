import os
import platform
import subprocess
import sys

import torch

from tvaudit.provenance import package_versions


def _cpu_record(**env) -> str:
    code = "from tvaudit.provenance import package_versions; print(package_versions()['cpu'])"
    return subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, check=True, capture_output=True,
                          text=True).stdout.strip()


def test_runs_record_the_instruction_set_their_floats_were_computed_with():
    # trained weights differ between ATen's kernel sets (and MKL's), so the record must name the one in use
    record = package_versions()["cpu"]
    assert record.endswith(f" ({platform.machine()}, {torch.backends.cpu.get_cpu_capability()})")
    assert _cpu_record(ATEN_CPU_CAPABILITY="default").endswith(f" ({platform.machine()}, DEFAULT)")
