"""tvaudit: task-vector edits of robot policies, audited in closed loop."""

__version__ = "0.1.0"
