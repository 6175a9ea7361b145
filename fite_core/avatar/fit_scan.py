"""Novel-scan animation (paper A.6): a trained model's features carried to a new template."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import AvatarConfig
from fite_core.avatar.features import idw_features
from fite_core.avatar.model import build_from_checkpoint, load_checkpoint
from fite_core.avatar.train import finish_run, open_run, run_training
from fite_core.data.subject import load_subject_frames
from fite_core.device import resolve_device
from fite_core.fileio import load_config
from fite_core.runs import CHECKPOINT_FILE, CONFIG_FILE, RunFolder


def fit_scan(
    avatar_run: str | Path,
    scans: str | Path,
    out: str | Path,
    template: str | Path | None = None,
    steps: int | None = None,
    device: str | torch.device | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Novel scan animation (A.6): features of the new subject's template points initialised
    from the trained model (kNN k=16 inverse distance from each subject's points, averaged
    over subjects), then only the features are optimised against the new scans."""
    avatar_run = Path(avatar_run)
    config = load_config(AvatarConfig, avatar_run / CONFIG_FILE)
    if steps is not None:
        config = dataclasses.replace(config, steps=int(steps))
    dev = resolve_device(device)
    ck = load_checkpoint(avatar_run / CHECKPOINT_FILE)
    nets, states, feats = build_from_checkpoint(avatar_run, config, ck, dev)
    tpl_path = Path(template) if template is not None else avatar_run / ck["subjects"][0][
        "template"]
    run = RunFolder(out)
    with run.lock():
        data = [load_subject_frames(scans, "train")]
        subjects = [{"name": data[0].name, "root": str(Path(scans).resolve())}]
        trainer, resumed = open_run(run, config, subjects, [tpl_path], dev, False, True)
        if resumed is None:
            trainer.nets.load_state_dict(nets.state_dict())
            dst = trainer.states[0].points_np
            init = np.mean([idw_features(st.points_np, f.cpu().numpy(), dst, k=16)
                            for st, f in zip(states, feats, strict=True)], axis=0)
            with torch.no_grad():
                trainer.features[0].copy_(torch.as_tensor(init, device=dev))
            trainer.make_optimizer()
        result = run_training(run, trainer, data, None, progress)
        finish_run(run, result, data, device)
    return result.record
