"""Tiny random MapAnything checkpoints from the real upstream classes, saved in the
released layout (``config.json`` + ``model.safetensors``), for the contract tests
and the offline end-to-end run.

Upstream is not on the package index: put the source checkouts on ``sys.path``
with ``VOLSURF_UPSTREAM`` (``os.pathsep``-separated folders: a map-anything
checkout, a UniCeption checkout, a vggt checkout), or install the packages
(``docs/models.md``). Nothing here is imported by volsurf itself.

    python tests/upstream_models.py mapanything OUT_FOLDER
"""

from __future__ import annotations

import copy
import os
import sys
from pathlib import Path

#: os.pathsep-separated upstream source folders added to sys.path.
UPSTREAM_ENV = "VOLSURF_UPSTREAM"
#: The smallest MapAnything the released config shapes allow: the DINOv2 encoder's
#: smallest size (ViT-S/14), 4 alternating-attention layers of width 64, thin heads.
TINY_MAPANYTHING_OVERRIDES = [
    "model=mapanything",
    "machine=default",
    "model/encoder=dinov2_large",
    "model.encoder.size=small",
    "model/info_sharing=aat_ifr_24_layers",
    "model.info_sharing.module_args.size=null",
    "model.info_sharing.module_args.depth=4",
    "+model.info_sharing.module_args.dim=64",
    "+model.info_sharing.module_args.num_heads=2",
    "model.info_sharing.module_args.indices=[1,2]",
    "model.pred_head.feature_head.feature_dim=32",
    "+model.task.ray_dirs_encoder_config.intermediate_dims=[32,32,32]",
    "+model.task.depth_encoder_config.intermediate_dims=[32,32,32]",
]


def add_upstream_paths() -> None:
    for p in reversed([p for p in os.environ.get(UPSTREAM_ENV, "").split(os.pathsep) if p]):
        if p not in sys.path:
            sys.path.insert(0, p)


def tiny_mapanything_config() -> dict:
    """The model config (the released config.json's shape) of a tiny MapAnything,
    composed by upstream's own Hydra configs."""
    from mapanything.models import _init_hydra_config, resolve_special_float
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("special_float"):
        OmegaConf.register_new_resolver("special_float", resolve_special_float)
    cfg = _init_hydra_config("configs/train.yaml", TINY_MAPANYTHING_OVERRIDES)
    return OmegaConf.to_container(cfg.model.model_config, resolve=True)


def save_tiny_mapanything(out: Path, seed: int = 0) -> Path:
    """Build a random tiny MapAnything from the real class (its encoder without
    torch hub) and save it in the released layout; returns ``out``."""
    import torch
    from mapanything.models import MapAnything

    from stages.reconstruct.mapanything import hub_free_encoder

    config = tiny_mapanything_config()
    torch.manual_seed(seed)
    with hub_free_encoder():
        model = MapAnything(**copy.deepcopy(config))  # the constructor adds classes to its config dicts
    model.save_pretrained(str(out), config=config)
    return Path(out)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    add_upstream_paths()
    kind, dest = sys.argv[1], Path(sys.argv[2])
    if kind != "mapanything":
        sys.exit(f"{kind}: only mapanything has a tiny random build (see docs/models.md for vggt)")
    print(save_tiny_mapanything(dest))
