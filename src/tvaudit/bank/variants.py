"""Expert variants of a bank: a skill's expert trained again under another training seed or LoRA rank.

The training-seed probe (paper, Supp. B) needs tau_i^(s) for K independent training runs of one
skill's expert, the LoRA-rank probe (Supp. `tab:rank`) tau_i at ranks {16, 32, 64} (alpha_LoRA = 2r).
A variant is trained by the bank's own recipe (`bank.build.Builder.expert`) from the bank's theta_base file,
so theta_base and theta_goal are the bank's, bitwise; only the expert's seed (LoRA init, minibatch
order, DAgger rollouts: the demonstrations are the bank's) or its rank changes. Replicate 0 at the
bank's rank is the bank's own expert, which is reused, not retrained.

Each variant is cached in its own directory, keyed by the bank (its config key and theta_base's
sha256) and the variant, built into a temporary directory renamed into place when complete, with a
manifest of its seed, rank, losses, DAgger rates and the sha256 of every file. Variants train on
worker processes like the bank's parts, and are the same for any number of workers.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from tvaudit.bank.bank import Bank, file_hashes, intact
from tvaudit.bank.build import PART_KEYS, Builder
from tvaudit.bank.config import BankConfig
from tvaudit.bank.parts import part_pool, run_parts
from tvaudit.errors import TvauditError
from tvaudit.files import publish_dir, staged_dir, write_json
from tvaudit.provenance import package_versions
from tvaudit.threads import torch_threads

VARIANT_FORMAT = 1


class Variant(BaseModel):
    """One expert of one skill: replicate r of the training-seed probe, at LoRA rank `rank` (None: the bank's)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    skill: str
    replicate: int = Field(0, ge=0)
    rank: int | None = Field(None, ge=1)

    @property
    def name(self) -> str:
        """The name its task vector goes by in a plan's sources (`tau:<name>`); replicate 0 at the bank's rank is
        the skill's own tau_i."""
        name = self.skill + (f"~seed{self.replicate}" if self.replicate else "")
        return name + (f"~rank{self.rank}" if self.rank is not None else "")


def variant_config(cfg: BankConfig, v: Variant) -> BankConfig:
    """The bank's recipe at the variant's rank (alpha_LoRA = 2r, as the bank's own experts)."""
    return cfg if v.rank is None else cfg.model_copy(update={"lora_rank": v.rank, "lora_alpha": 2.0 * v.rank})


def is_bank_expert(bank: Bank, v: Variant) -> bool:
    cfg = variant_config(bank.config, v)
    return v.replicate == 0 and (cfg.lora_rank, cfg.lora_alpha) == (bank.config.lora_rank, bank.config.lora_alpha)


def variant_dir(bank: Bank, v: Variant) -> Path:
    key = hashlib.sha256(json.dumps({"format": VARIANT_FORMAT, "bank": bank.manifest["key"],
                                     "base": bank.manifest["files"]["base.safetensors"], **v.model_dump()},
                                    sort_keys=True).encode()).hexdigest()[:12]
    return bank.root.parent / "variants" / bank.root.name / f"{v.name}-{key}"


def _vector_file(root: Path, skill: str) -> Path:
    return root / "vectors" / f"{skill}.safetensors"


def _check(bank: Bank, variants: Sequence[Variant]) -> None:
    for v in variants:
        if v.skill not in bank.skills:
            raise TvauditError(f"bank {bank.root.name} has no skill {v.skill!r} (its skills: {', '.join(bank.skills)})")


def _build_variant(bank_root: str, cfg_json: str, variant_json: str, out: str, log: Callable[[str], None] | None = None
                   ) -> dict:
    """Train one variant into `out` (a fresh temporary directory) and write its manifest; runs in a worker process
    (log None: its lines come back under "log") or inline."""
    bank, v, out_dir, lines = Path(bank_root), Variant.model_validate_json(variant_json), Path(out), []
    cfg = variant_config(BankConfig.model_validate_json(cfg_json), v)
    builder = Builder(cfg, out_dir, log or lines.append, base=bank / "base.safetensors")
    for sub in ("experts", "dense", "vectors"):
        (out_dir / sub).mkdir()
    with torch_threads(1):
        builder.expert(v.skill, v.replicate)
    manifest = {"format": VARIANT_FORMAT, "variant": v.model_dump(), "name": v.name, "bank": bank.name,
                "bank_key": json.loads((bank / "manifest.json").read_text())["key"],
                "expert_seed": builder.expert_seed(v.skill, v.replicate), "lora_rank": cfg.lora_rank,
                "lora_alpha": cfg.lora_alpha, "demos": builder.manifest["demos"],
                "embeddings": builder.manifest["embeddings"], **{k: builder.manifest[k] for k in PART_KEYS},
                "versions": package_versions()}
    manifest["files"] = file_hashes(out_dir)
    write_json(out_dir / "manifest.json", manifest)
    return {"variant": variant_json, "log": lines}


def variant_vectors(bank: Bank, variants: Sequence[Variant], build: bool = True, workers: int | None = None,
                    log: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Variant name -> its task vector file: the bank's own for replicate 0 at the bank's rank, else the cached
    variant's, trained first where missing or damaged (build False: a missing one is an error)."""
    _check(bank, variants)
    log = log or (lambda _m: None)
    out: dict[str, Path] = {}
    todo: list[Variant] = []
    for v in dict.fromkeys(variants):
        if is_bank_expert(bank, v):
            out[v.name] = bank.vectors[v.skill]
        elif intact(variant_dir(bank, v)) is not None:
            out[v.name] = _vector_file(variant_dir(bank, v), v.skill)
        elif not build:
            raise TvauditError(f"expert variant {v.name} of bank {bank.root.name} is not built (or damaged); run the "
                               "audit or study that asks for it to train it")
        else:
            todo.append(v)
    if todo:
        _train(bank, todo, workers, log)
        out.update({v.name: _vector_file(variant_dir(bank, v), v.skill) for v in todo})
    return {v.name: out[v.name] for v in dict.fromkeys(variants)}


def _train(bank: Bank, todo: list[Variant], workers: int | None, log: Callable[[str], None]) -> None:
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise TvauditError(f"workers must be >= 1 (got {workers})")
    with ExitStack() as staged:
        tmp = {v: staged.enter_context(staged_dir(variant_dir(bank, v))) for v in todo}
        log(f"expert variants of {bank.root.name}: {', '.join(v.name for v in todo)}")
        jobs = [(str(bank.root), bank.config.model_dump_json(), v.model_dump_json(), str(tmp[v])) for v in todo]
        with part_pool(min(workers, len(jobs))) as pool:
            for result in run_parts(_build_variant, jobs, pool, log):
                v = Variant.model_validate_json(result["variant"])
                publish_dir(tmp[v], variant_dir(bank, v))  # a damaged one in its place (an intact one was not rebuilt)

