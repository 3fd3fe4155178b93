"""Suite-wide test setup."""

import os

# The test policies are tiny: one intra-op thread avoids torch's threads spinning
# against the simulators and the other test processes for the same two cores.
# Set before any test module imports torch; subprocesses inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")
