"""Diagnostics: forward-only and landscape probes of an audited run, read against its
closed-loop results (paper Supp. A, D, E, G, H).

One module per probe, each a pure function of (model or policy, weights, data) with no rollout
inside, plus the plan entry that runs it: alignment score (`alignment`), its calibration against
the audit's outcomes (`calibration`), layerwise linear CKA (`cka`), sampled perturbation
sensitivity (`sharpness`), the interference graph and cosine geometry (`interference`), open-loop
action agreement (`action_agreement`), energy concentration (`energy`), and the teacher-forced loss
along the `path` entry's edit paths (`paths`). Each probe declares what it reads, which probes'
results it reads (they run first) and whether it runs by default (diagnostics.base). Importing this
package registers the probes (the `tvaudit.kinds` entry point does it for every plan); `diagnose(run_dir)`
computes a run's diagnostics into diagnostics.json.
"""

# Importing a probe module registers its entry kind; the report lists their sections in this order.
from tvaudit.diagnostics import alignment  # noqa: F401, I001
from tvaudit.diagnostics import calibration  # noqa: F401
from tvaudit.diagnostics import cka  # noqa: F401
from tvaudit.diagnostics import sharpness  # noqa: F401
from tvaudit.diagnostics import interference  # noqa: F401
from tvaudit.diagnostics import action_agreement  # noqa: F401
from tvaudit.diagnostics import energy  # noqa: F401
from tvaudit.diagnostics import paths  # noqa: F401  (the `path` entry's loss)
from tvaudit.diagnostics.run import DIAGNOSTICS, Diagnose, diagnose, plan_probes

__all__ = ["DIAGNOSTICS", "Diagnose", "diagnose", "plan_probes"]
