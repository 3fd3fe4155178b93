"""`tvaudit serve`: hold a policy resident and answer inference and in-place edits over HTTP."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from tvaudit.cli.help import SERVE
from tvaudit.errors import TvauditError
from tvaudit.policies.allowed_paths import AllowedDirs
from tvaudit.policies.protocol import DEFAULT_MAX_BATCH, TOKEN_ENV

FAMILIES = ("embedded", "mergevla", "openvla-oft", "lerobot")


def _load(policy: str, checkpoint: Path, device: Optional[str], image_size: int, unnorm_key: Optional[str],
          center_crop: bool, action_head_class: Optional[str], proprio_projector_class: Optional[str]):
    """(policy, obs_spec override or None) for one family."""
    if policy == "embedded":
        from tvaudit.policies.embedded import EmbeddedPolicy

        return EmbeddedPolicy.from_checkpoint(checkpoint), None  # it declares its obs_spec
    if policy in ("mergevla", "openvla-oft"):
        import torch

        from tvaudit.policies.adapters.oft import OFTConfig, OFTPolicy

        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        classes = {k: v for k, v in (("action_head_class", action_head_class),
                                     ("proprio_projector_class", proprio_projector_class)) if v}
        cfg = OFTConfig(prompt="qwen" if policy == "mergevla" else "openvla", image_size=image_size, unnorm_key=unnorm_key, center_crop=center_crop, device=device,
                        dtype="bfloat16" if device.startswith("cuda") else "float32", **classes)
        return OFTPolicy.load(checkpoint, cfg), None
    from tvaudit.policies.adapters.lerobot import LeRobotVLAPolicy  # only here: it needs lerobot

    return LeRobotVLAPolicy.load(checkpoint, device=device), None


def serve(
    policy: Annotated[str, typer.Option("--policy", help=f"Policy family: {', '.join(FAMILIES)}.")],
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="theta_goal: a checkpoint file or dir.")],
    host: Annotated[str, typer.Option("--host", help="Address to listen on (0.0.0.0 for other machines).")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="Port (0: any free port, printed).")] = 8777,
    device: Annotated[Optional[str], typer.Option("--device", help="torch device (default: cuda if available).")] = None,
    image_size: Annotated[int, typer.Option("--image-size", help="mergevla / openvla-oft: image side the model reads.")] = 224,
    unnorm_key: Annotated[Optional[str], typer.Option("--unnorm-key", help="mergevla: dataset_statistics.json key.")] = None,
    center_crop: Annotated[bool, typer.Option("--center-crop/--no-center-crop", help="mergevla: 0.9-area crop.")] = True,
    action_head_class: Annotated[Optional[str], typer.Option(
        "--action-head-class", help="mergevla: module:Class of the action head (default: OFT's L1RegressionActionHead).")] = None,
    proprio_projector_class: Annotated[Optional[str], typer.Option(
        "--proprio-projector-class", help="mergevla: module:Class of the proprio projector (default: OFT's).")] = None,
    request_timeout: Annotated[float, typer.Option("--request-timeout", help="Seconds a client may stall.")] = 60.0,
    lease: Annotated[float, typer.Option("--lease", help="Seconds an idle worker's claim on the server lasts.")] = 120.0,
    token: Annotated[Optional[str], typer.Option(
        "--token", envvar=TOKEN_ENV, show_default=False,
        help="Shared token every client must send (required unless --host is loopback; prefer the env var).")] = None,
    allow_dir: Annotated[Optional[list[Path]], typer.Option(
        "--allow-dir", help="Directory whose files edits may read (repeatable; default: the checkpoint's directory).")] = None,
    max_batch: Annotated[int, typer.Option("--max-batch", help="Most rows per inference request.")] = DEFAULT_MAX_BATCH,
    max_body_mb: Annotated[Optional[float], typer.Option(
        "--max-body-mb", help="Largest request body in MB (default: twice --max-batch rows of the policy's inputs + 1 MiB).")] = None,
) -> None:
    """Serve a policy so audits in other processes / venvs / machines use it (RemotePolicy)."""
    from tvaudit.policies.protocol import ArraySpec
    from tvaudit.policies.server import PolicyServer, is_loopback
    from tvaudit.rollout.conditions import FileHasher

    # every refusal before the checkpoint is hashed and loaded (minutes for a 7B VLA)
    if policy not in FAMILIES:
        raise TvauditError(f"--policy {policy!r}: choose one of {', '.join(FAMILIES)}")
    if not checkpoint.exists():
        raise TvauditError(f"--checkpoint {checkpoint}: no such file or directory")
    if not token and not is_loopback(host):
        raise TvauditError(f"--host {host} is reachable from other machines: give a shared token with --token or "
                           f"{TOKEN_ENV} (clients send it with RemotePolicy(token=...) or the same variable)")
    if max_batch < 1:
        raise TvauditError(f"--max-batch {max_batch}: must be >= 1")
    if max_body_mb is not None and not max_body_mb > 0:
        raise TvauditError(f"--max-body-mb {max_body_mb}: must be > 0")
    allowed = AllowedDirs(allow_dir or [checkpoint if checkpoint.is_dir() else checkpoint.parent])
    console = Console(stderr=True)
    console.print(f"hashing {checkpoint} (the policy identity of every condition) ...")
    identity = f"sha256:{FileHasher()(checkpoint)}"
    resident, spec = _load(policy, checkpoint, device, image_size, unnorm_key, center_crop, action_head_class,
                           proprio_projector_class)
    obs_spec = None if spec is None else {k: ArraySpec(shape, dtype) for k, (shape, dtype) in spec.items()}
    metadata = {"family": policy, "checkpoint": str(checkpoint.resolve()), "identity": identity}
    try:
        server = PolicyServer(resident, host=host, port=port, obs_spec=obs_spec, request_timeout=request_timeout,
                              metadata=metadata, lease_s=lease, token=token, allow_dirs=allowed.dirs,
                              max_batch=max_batch, max_body=None if max_body_mb is None else int(max_body_mb * 1e6))
    except OSError as e:
        raise TvauditError(f"cannot listen on {host}:{port} ({e}); pick another --port") from e
    console.print(("token required" if token else "no token (loopback only)") + "; edits may read only under "
                  + ", ".join(map(str, allowed.dirs)))
    console.print(f"serving {type(resident).__name__} ({policy}, {identity[:19]}...) at {server.url}")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    app.command("serve", rich_help_panel=SERVE)(serve)
