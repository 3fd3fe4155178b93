"""The model bank (theta_base, theta_goal, LoRA experts, task vectors) and its no-edit evaluation."""

from tvaudit.bank.bank import Bank, bank_dir, load_bank, open_bank
from tvaudit.bank.build import build_bank
from tvaudit.bank.config import BankConfig, resolve_config
from tvaudit.bank.evaluate import EvalRow, evaluate_bank

__all__ = ["Bank", "BankConfig", "EvalRow", "bank_dir", "build_bank", "evaluate_bank", "load_bank", "open_bank",
           "resolve_config"]
