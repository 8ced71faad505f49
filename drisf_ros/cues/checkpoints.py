"""Reading the authors' torch checkpoints of the learned providers (PSM-Net, RAFT)."""

from __future__ import annotations

from pathlib import Path

import torch

from drisf_ros.cues.base import CueUnavailableError


def read_state_dict(path: Path, network: str, hint: str) -> dict[str, torch.Tensor]:
    """A torch.save'd state dict, bare or under ``'state_dict'``, with nn.DataParallel's ``module.`` prefixes removed.

    An absent, unreadable or foreign file raises CueUnavailableError naming ``network`` and ending in ``hint``.
    """
    if not path.is_file():
        msg = f'{network} checkpoint {path} does not exist; {hint}'
        raise CueUnavailableError(msg)
    try:
        blob = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises several types for corrupt or foreign files
        msg = f'{network} checkpoint {path} is unreadable ({type(err).__name__}: {err}); {hint}'
        raise CueUnavailableError(msg) from err
    state = blob.get('state_dict', blob) if isinstance(blob, dict) else None
    if not isinstance(state, dict):
        msg = f'{network} checkpoint {path} holds no state_dict; {hint}'
        raise CueUnavailableError(msg)
    # Saved from nn.DataParallel: every name starts with 'module.'.
    return {k.removeprefix('module.'): v for k, v in state.items()}
