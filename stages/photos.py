"""Helpers the photo-domain stages share (``segment``, ``sfm``, ``render``): a
scene's images, the mask each one uses and where it came from.

A photo scene reaches the stages as the ingest stage's copy of its folder
(``artifacts/ingest/<id>/source/``: ``images/``, optional ``masks/``,
``cameras.json``, ``prompt.txt`` and the mesh). User masks always win; an
image without one uses the ``segment`` stage's mask.
"""

from __future__ import annotations

from pathlib import Path

from stages import artifacts as art

#: The ingest stage's copy of the scene folder (``stages.ingest.SOURCE_DIR``).
SOURCE_DIR = art.SOURCE_DIR
#: The segment stage's per-image record (box, score, mask area).
SEGMENTS = art.SEGMENTS_FILE
SUFFIXES = (".png", ".jpg", ".jpeg")  # stages.sources.PHOTO_SUFFIXES
CAMERAS_FILE = art.CAMERAS_FILE
PROMPT_FILE = art.PROMPT_FILE


def photo_domain(domain) -> bool:
    """Whether a domain can hold photo scenes: a folder source (generators make meshes only)."""
    return not str(getattr(domain, "source", "") or "").startswith("generator:")


def is_photo(inp) -> bool:
    return inp.rows["ingest"].get("format") == "photos"


def scene_dir(inp) -> Path:
    """The ingest stage's copy of the photo scene."""
    return inp.path("ingest", SOURCE_DIR)


def _stems(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in SUFFIXES}


def scene_images(scene: Path) -> list[tuple[Path, Path | None]]:
    """(image, user mask or None) per photo of a scene, in file-name order."""
    masks = _stems(scene / "masks")
    return [(p, masks.get(p.stem)) for p in _stems(scene / "images").values()]


def has_cameras(scene: Path) -> bool:
    return (scene / CAMERAS_FILE).is_file()


def segments(inp) -> dict:
    """The segment stage's per-image record ({} when it predicted nothing)."""
    if "segment" not in inp.artifact_dirs or not inp.path("segment", SEGMENTS).is_file():
        return {}

    return art.read_json(inp.path("segment", SEGMENTS))


def view_masks(inp) -> list[tuple[Path, Path | None, str | None, dict]]:
    """Per image: (image, mask path or None, mask source, segment record).

    Mask source ``user`` (the scene's masks/), ``grounded_sam2`` (the segment
    stage's), or None when neither exists.
    """
    segs = segments(inp)
    seg_dir = inp.path("segment") if "segment" in inp.artifact_dirs else None
    out = []
    for img, user in scene_images(scene_dir(inp)):
        if user is not None:
            out.append((img, user, "user", {}))
        elif img.stem in segs and seg_dir is not None:
            seg = segs[img.stem]
            out.append((img, seg_dir / seg["mask"], seg.get("backend", "grounded_sam2"), seg))
        else:
            out.append((img, None, None, {}))
    return out
