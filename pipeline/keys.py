"""Identity of a stage's output for one asset, and per-asset seeds.

A key is the hash of the canonical JSON of (stage, version, significant
config, asset seed, parent key). The first stage's parent key is the asset
id, itself a content hash, so every key covers the input's content and the
whole upstream chain: change one field and exactly that stage and those
below it get new keys.
"""

from __future__ import annotations

import hashlib

from stages.base import canonical_hash, significant_config

KEY_HEX = 32
CONFIG_HASH_HEX = 16


def asset_seed(domain_seed: int, asset_id: str, stage: str) -> int:
    """Deterministic 63-bit seed for (domain seed, asset, stage)."""
    digest = hashlib.sha256(f"{int(domain_seed)}/{asset_id}/{stage}".encode()).digest()
    return int.from_bytes(digest[:8], "big") & ((1 << 63) - 1)


def config_hash(cfg) -> str:
    """Hash of the significant fields of a stage config."""
    return canonical_hash(significant_config(cfg))[:CONFIG_HASH_HEX]


def stage_key(stage, cfg, seed: int, parent_key: str) -> str:
    """Identity key of ``stage`` run with ``cfg`` and ``seed`` on ``parent_key``."""
    return canonical_hash(
        {
            "stage": stage.name,
            "version": stage.version,
            "config": significant_config(cfg),
            "seed": seed,
            "parent": parent_key,
        }
    )[:KEY_HEX]
