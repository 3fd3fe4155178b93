"""PyTorch `.pt` state dicts, read only through torch.load(weights_only=True).

tvaudit never unpickles arbitrary code: a file that needs more than tensors,
containers and plain numbers is refused with an explanation. A .pt file has to
be deserialized whole (that is the format); it is memory-mapped where the file
format allows and only one file per reader is kept resident.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from tvaudit.errors import TvauditError
from tvaudit.weights.source import SingleFileSource, TensorInfo

# Wrapper prefixes added by training code around the real module names.
WRAPPER_PREFIXES = ("module.", "_orig_mod.")
# Keys under which training scripts nest the state dict next to step counters etc.
NESTED_STATE_KEYS = ("state_dict", "model_state_dict", "model", "module")

CONVERT_HINT = (
    "convert it once, in an environment where you trust the file, to safetensors: "
    "python -c \"import torch; from safetensors.torch import save_file; "
    "sd = torch.load('IN.pt', weights_only=False); sd = sd.state_dict() if hasattr(sd, 'state_dict') else sd; "
    "save_file({k: v.contiguous() for k, v in sd.items()}, 'OUT.safetensors')\""
)


def load_pt_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a .pt/.pth/.bin state dict, wrapper prefixes (DDP `module.`) stripped."""
    path = Path(path)
    if not path.is_file():
        raise TvauditError(f"{path}: no such file")
    obj = _weights_only_load(path)
    state = _state_dict_of(obj, path)
    return strip_wrapper_prefixes(state)


def _weights_only_load(path: Path):
    try:
        try:
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:
            # Legacy (pre-zip) files cannot be memory-mapped; read them plainly.
            if "mmap" not in str(e):
                raise
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise TvauditError(
            f"{path}: refused to load: it needs more than plain tensors to unpickle "
            f"(torch.load(weights_only=True) said: {first}). tvaudit never unpickles arbitrary code, "
            f"because a pickle can run any program. To use this checkpoint, {CONVERT_HINT}"
        ) from e
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise TvauditError(f"{path}: not a readable PyTorch checkpoint (corrupt or truncated?): {e}") from e


def _state_dict_of(obj, path: Path) -> dict[str, torch.Tensor]:
    if not isinstance(obj, dict):
        raise TvauditError(f"{path}: holds a {type(obj).__name__}, not a state dict (a dict of tensors)")
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return dict(obj)
    nested = [k for k in NESTED_STATE_KEYS if isinstance(obj.get(k), dict)]
    if len(nested) == 1:
        return _state_dict_of(obj[nested[0]], path)
    non_tensor = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    raise TvauditError(
        f"{path}: not a flat state dict: {len(non_tensor)} entries are not tensors "
        f"(first: {', '.join(map(str, non_tensor[:5]))}); expected a dict of tensors, or one nested under "
        f"one of {', '.join(NESTED_STATE_KEYS)}"
    )


def strip_wrapper_prefixes(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove `module.` (DDP) / `_orig_mod.` (torch.compile) when every key carries it."""
    changed = True
    while changed and state:
        changed = False
        for prefix in WRAPPER_PREFIXES:
            if all(k.startswith(prefix) for k in state):
                state = {k[len(prefix):]: v for k, v in state.items()}
                changed = True
    return state


class PtFile(SingleFileSource):
    """One .pt state dict as a TensorSource; loaded on first access, droppable with release()."""

    layout = "pt"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        state = load_pt_state_dict(self.path)
        self._info = {k: TensorInfo(tuple(v.shape), v.dtype) for k, v in state.items()}
        self._state: dict[str, torch.Tensor] | None = None  # loaded again on demand, after release()
        del state

    def get(self, key: str) -> torch.Tensor:
        if key not in self._info:
            raise self._missing(key)
        if self._state is None:
            self._state = load_pt_state_dict(self.path)
        return self._state[key].clone()

    def release(self) -> None:
        """Drop the deserialized file; the next get() loads it again."""
        self._state = None
