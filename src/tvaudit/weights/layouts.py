"""Open full checkpoints in the layouts people have, detecting the layout from the files.

Layouts: one .safetensors file ("safetensors"); a Hugging Face sharded dir
("sharded"); a LeRobot policy dir, config.json + model.safetensors ("lerobot");
a MergeVLA / OpenVLA-OFT dir, Hugging Face VLM weights plus
`action_head--*checkpoint.pt` / `proprio_projector--*checkpoint.pt` whose keys
appear under `action_head.` / `proprio_projector.` ("mergevla"); a lone .pt
state dict ("pt"). PEFT adapters are not full weights: see lora.LoraAdapter and
task_vector.open_task_vector.
"""

from __future__ import annotations

import json
from pathlib import Path

from tvaudit.errors import TvauditError
from tvaudit.weights.composite import PrefixedSource
from tvaudit.weights.pt import PtFile
from tvaudit.weights.source import SafetensorsFile, ShardedSafetensors, TensorSource

SINGLE = "model.safetensors"
INDEX = ShardedSafetensors.INDEX
ADAPTER_CONFIG = "adapter_config.json"
ADAPTER_SUBDIR = "lora_adapter"
# Modules OpenVLA-OFT / MergeVLA save next to the VLM, as torch.save of (DDP) state dicts.
HEAD_MODULES = ("action_head", "proprio_projector", "noisy_action_projector")
PT_SUFFIXES = (".pt", ".pth", ".bin")
LAYOUT_ALIASES = {"openvla-oft": "mergevla", "oft": "mergevla", "single": "safetensors", "hf": "sharded"}
LAYOUTS = ("safetensors", "sharded", "lerobot", "mergevla", "pt")

LOOKED_FOR = (
    f"{INDEX} (sharded Hugging Face dir), {SINGLE} (single file; with a LeRobot config.json: LeRobot policy), "
    "action_head--*checkpoint.pt (MergeVLA / OpenVLA-OFT dir), "
    f"{ADAPTER_CONFIG} (PEFT adapter; open it with open_task_vector)"
)


class LeRobotPolicy(SafetensorsFile):
    """A LeRobot policy dir: config.json (with the policy "type") + model.safetensors."""

    layout = "lerobot"

    def __init__(self, directory: str | Path):
        directory = Path(directory)
        self.config = _read_json(directory / "config.json")
        self.policy_type: str | None = self.config.get("type")
        super().__init__(directory / SINGLE)
        self.directory = directory


def head_checkpoints(directory: Path) -> dict[str, Path]:
    """{module name: its `<module>--*checkpoint.pt`} found in an OpenVLA-OFT / MergeVLA dir."""
    found = {}
    for name in HEAD_MODULES:
        matches = sorted(directory.glob(f"{name}--*checkpoint.pt"))
        if len(matches) > 1:
            raise TvauditError(
                f"{directory}: {len(matches)} {name} checkpoints ({', '.join(m.name for m in matches)}); "
                "keep exactly one (the step you mean) in the directory"
            )
        if matches:
            found[name] = matches[0]
    return found


def open_checkpoint(path: str | Path, layout: str | None = None) -> TensorSource:
    """Full weights of a checkpoint, read lazily; `layout` forces a layout instead of detecting it."""
    path = Path(path)
    if not path.exists():
        raise TvauditError(f"{path}: no such file or directory")
    if layout is not None:
        forced = LAYOUT_ALIASES.get(layout, layout)
        if forced == "peft":
            raise _adapter_not_full(path)
        if forced not in LAYOUTS:
            raise TvauditError(
                f"unknown checkpoint layout {layout!r}; known: {', '.join(LAYOUTS)} "
                f"(aliases: {', '.join(sorted(LAYOUT_ALIASES))})"
            )
        return _open_as(path, forced)
    return _open_as(path, detect_layout(path))


def as_source(checkpoint: str | Path | TensorSource) -> TensorSource:
    """A TensorSource as is, or a path opened with open_checkpoint."""
    return checkpoint if isinstance(checkpoint, TensorSource) else open_checkpoint(checkpoint)


def detect_layout(path: Path) -> str:
    """The layout name of a checkpoint path (see the module docstring)."""
    path = Path(path)
    if path.is_file():
        if path.suffix == ".safetensors":
            return "safetensors"
        if path.name.endswith(".index.json"):
            return "sharded"
        if path.suffix in PT_SUFFIXES:
            return "pt"
        raise TvauditError(f"{path}: not a checkpoint file (expected .safetensors, .index.json, or .pt/.pth/.bin)")
    if (path / ADAPTER_CONFIG).is_file():
        return "peft"
    if head_checkpoints(path):
        return "mergevla"
    if (path / INDEX).is_file():
        return "sharded"
    if (path / SINGLE).is_file():
        return "lerobot" if _is_lerobot_config(path / "config.json") else "safetensors"
    present = sorted(p.name for p in path.iterdir())[:8]
    raise TvauditError(
        f"{path}: no known checkpoint layout. Looked for: {LOOKED_FOR}. "
        f"Found: {', '.join(present) if present else 'an empty directory'}"
    )


def _open_as(path: Path, layout: str) -> TensorSource:
    if layout == "peft":
        raise _adapter_not_full(path)
    if layout == "pt":
        if not path.is_file():
            raise TvauditError(f"{path}: layout 'pt' needs a .pt/.pth/.bin file")
        return PtFile(path)
    if layout == "safetensors":
        file = path if path.is_file() else path / SINGLE
        if not file.is_file():
            raise TvauditError(f"{path}: layout 'safetensors' needs a .safetensors file or a dir with {SINGLE}")
        return SafetensorsFile(file)
    if layout == "sharded":
        if path.is_file():
            return ShardedSafetensors(path.parent, path.name)
        if not (path / INDEX).is_file():
            raise TvauditError(f"{path}: layout 'sharded' needs {INDEX} in the directory")
        return ShardedSafetensors(path)
    if layout == "lerobot":
        if not (path.is_dir() and (path / "config.json").is_file() and (path / SINGLE).is_file()):
            raise TvauditError(f"{path}: layout 'lerobot' needs a directory with config.json and {SINGLE}")
        return LeRobotPolicy(path)
    return _open_mergevla(path)


def _open_mergevla(path: Path) -> TensorSource:
    if not path.is_dir():
        raise TvauditError(f"{path}: layout 'mergevla' needs a directory")
    heads = head_checkpoints(path)
    if not heads:
        raise TvauditError(f"{path}: layout 'mergevla' needs action_head--*checkpoint.pt in the directory")
    vlm = vlm_weights(path)
    if vlm is None:
        if (path / ADAPTER_SUBDIR / ADAPTER_CONFIG).is_file():
            raise TvauditError(
                f"{path}: a MergeVLA / OpenVLA-OFT expert dir holds a LoRA adapter ({ADAPTER_SUBDIR}/), not full "
                "VLM weights; use open_task_vector(expert, base) (CLI: tvaudit vector EXPERT BASE)"
            )
        raise TvauditError(f"{path}: has head checkpoints but no VLM weights ({INDEX} or {SINGLE})")
    parts = [("", vlm)] + [(f"{name}.", PtFile(file)) for name, file in heads.items()]
    return PrefixedSource(parts, path, layout="mergevla")


def vlm_weights(directory: Path) -> TensorSource | None:
    """The Hugging Face weights of a dir (sharded or single file), or None."""
    if (directory / INDEX).is_file():
        return ShardedSafetensors(directory)
    if (directory / SINGLE).is_file():
        return SafetensorsFile(directory / SINGLE)
    return None


def _adapter_not_full(path: Path) -> TvauditError:
    return TvauditError(
        f"{path}: a PEFT adapter holds low-rank deltas, not full weights; read it with "
        "LoraAdapter(path) or open_task_vector(adapter, base) (CLI: tvaudit vector ADAPTER BASE)"
    )


def _is_lerobot_config(config: Path) -> bool:
    # LeRobot configs name the policy "type"; transformers configs carry "architectures" / "model_type".
    if not config.is_file():
        return False
    cfg = _read_json(config)
    return isinstance(cfg.get("type"), str) and "architectures" not in cfg and "model_type" not in cfg


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise TvauditError(f"{path}: not readable JSON ({e})") from e
    if not isinstance(data, dict):
        raise TvauditError(f"{path}: expected a JSON object")
    return data
