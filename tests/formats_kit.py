"""Make FBX / Collada / USDZ / .blend / 3DS copies of a GLB we have, with the converters volsurf uses, so the
format tests and ``bench/convert.py`` read real files and no third-party FBX is committed.

``python tests/formats_kit.py SRC.glb OUT.fbx [OUT.dae ...]`` runs inside Blender (``bpy``); from Python,
:func:`make` runs it in a child process (and Assimp for ``.3ds``). Options of the Blender run, as
``--key=value`` after the outputs: ``--absolute-textures`` (FBX names its images by absolute path, not
embedded), ``--script=MARKER`` (a .blend with a registered text block that writes MARKER when run).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

#: Seconds a kit export may take (Blender starts in about 2 s; the duck exports in under 1 s).
KIT_TIMEOUT_S = 120


def make(src: Path, outs: list[Path], *options: str) -> None:
    """Write each of ``outs`` (by suffix) from the GLB ``src``."""
    blender = [o for o in outs if o.suffix != ".3ds"]
    if blender:
        subprocess.run(
            [sys.executable, __file__, str(src), *map(str, blender), *options],
            check=True,
            capture_output=True,
            timeout=KIT_TIMEOUT_S,
        )
    for o in outs:
        if o.suffix == ".3ds":
            _assimp_3ds(src, o)


def _assimp_3ds(src: Path, out: Path) -> None:
    """A z-up 3DS of ``src``: Assimp's 3DS writer drops node transforms and writes coordinates as they
    are, while its reader turns 3DS z-up into y-up; so the scene is flattened and turned z-up first."""
    import tempfile

    import numpy as np
    import trimesh

    mesh = trimesh.load(src, force="scene", process=False).to_geometry()
    mesh.apply_transform(np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]]))  # y up -> z up
    with tempfile.TemporaryDirectory() as tmp:
        flat = Path(tmp) / "flat.glb"
        mesh.export(flat)
        subprocess.run(["assimp", "export", str(flat), str(out), "-f3ds"], check=True, capture_output=True)


def _blender(src: str, outs: list[str], options: dict) -> None:
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=src)
    for out in outs:
        ext = os.path.splitext(out)[1]
        if ext == ".fbx":
            if "absolute-textures" in options:
                for img in bpy.data.images:  # unpack next to where the option says, name it by absolute path
                    folder = options["absolute-textures"]
                    img.filepath_raw = os.path.join(folder, f"{img.name}.png")
                    img.save()
                bpy.ops.export_scene.fbx(filepath=out, path_mode="ABSOLUTE", embed_textures=False)
            else:
                bpy.ops.export_scene.fbx(filepath=out, path_mode="COPY", embed_textures=True)
        elif ext == ".dae":
            bpy.ops.wm.collada_export(filepath=out)
        elif ext in (".usdz", ".usd", ".usdc", ".usda"):
            bpy.ops.wm.usd_export(filepath=out)
        elif ext == ".blend":
            if "script" in options:
                text = bpy.data.texts.new("on_load.py")
                text.write(f"open({options['script']!r}, 'w').write('ran')\n")
                text.use_module = True  # "Register": runs when the file is opened with scripts allowed
            bpy.ops.file.pack_all()
            bpy.ops.wm.save_as_mainfile(filepath=out)
        else:
            raise SystemExit(f"formats_kit: cannot write {ext}")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    opts = dict(([*a[2:].split("=", 1), ""])[:2] for a in sys.argv[1:] if a.startswith("--"))
    _blender(args[0], args[1:], opts)
