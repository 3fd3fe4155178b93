"""tvaudit: task-vector edits of robot policies, audited in closed loop."""

from tvaudit import isa as _isa

_isa.pin()  # before anything of tvaudit's loads torch or numpy (tvaudit.isa)

__version__ = "0.1.0"
