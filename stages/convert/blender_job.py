"""One conversion in Blender (``bpy``): ``python blender_job.py IN OUT.glb ROOT``; run by
:mod:`stages.convert.blender` in a child process of the ingest worker, never imported by volsurf.

It imports ``IN`` (FBX, Collada, USD/USDZ or a .blend) into an empty scene and exports one binary glTF
with the images embedded. The hostile-input rules hold here:

* a .blend is opened with script auto-execution off (no registered text block, driver expression or
  handler from the file runs);
* every image the file names is resolved; one that does not lie inside ``ROOT`` (the staging folder
  holding only the source file and the sidecars the scan allowed) is removed before export, never
  embedded, and reported; a missing one is looked up by its base name inside ``ROOT`` (FBX files often
  hold the artist's absolute Windows path);

and the last line on stdout is a JSON report: ``{"blender": version, "warnings": [...], "images": n}``.
"""

import json
import os
import sys


def _inside(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def _images(bpy, root: str, warnings: list) -> int:
    """Resolve, relink or drop every image; the number kept."""
    by_name: dict = {}
    for folder, _dirs, files in os.walk(root):
        for f in files:
            by_name.setdefault(f.lower(), []).append(os.path.join(folder, f))
    kept = 0
    for img in list(bpy.data.images):
        if img.packed_file is not None or img.source in ("GENERATED", "VIEWER"):
            kept += img.packed_file is not None
            continue
        raw = img.filepath_raw or img.filepath
        path = os.path.realpath(bpy.path.abspath(raw)) if raw else ""
        if not (path and _inside(path, root) and os.path.isfile(path)):
            base = os.path.basename(raw.replace("\\", "/")).lower() if raw else ""
            cands = by_name.get(base, [])
            if len(cands) == 1:
                path = os.path.realpath(cands[0])
                img.filepath = path
            else:
                why = "outside the source root" if path and not _inside(path, root) else "not found"
                warnings.append(f"texture {raw[:200]!r}: {why}, not read")
                bpy.data.images.remove(img)
                continue
        kept += 1
    return kept


def main(src: str, dst: str, root: str) -> None:
    import bpy

    root = os.path.realpath(root)
    ext = os.path.splitext(src)[1].lower()
    warnings: list = []
    bpy.context.preferences.filepaths.use_scripts_auto_execute = False
    if ext == ".blend":
        bpy.ops.wm.open_mainfile(filepath=src, load_ui=False, use_scripts=False)
        if bpy.app.autoexec_fail:
            warnings.append("the .blend holds scripts set to run on load: not run (auto-exec off)")
    else:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.context.preferences.filepaths.use_scripts_auto_execute = False
        if ext == ".fbx":
            bpy.ops.import_scene.fbx(filepath=src, use_image_search=False)
        elif ext == ".dae":
            bpy.ops.wm.collada_import(filepath=src)
        elif ext in (".usd", ".usda", ".usdc", ".usdz"):
            bpy.ops.wm.usd_import(filepath=src)
        else:
            raise SystemExit(f"blender_job: no importer for {ext}")
    images = _images(bpy, root, warnings)
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    if not meshes:
        raise SystemExit("the file holds no mesh object")
    bpy.ops.export_scene.gltf(
        filepath=dst,
        export_format="GLB",
        export_yup=True,
        export_apply=True,
        export_animations=False,
        export_cameras=False,
        export_lights=False,
        use_visible=False,
        export_image_format="AUTO",
    )
    print(json.dumps({"blender": bpy.app.version_string, "warnings": warnings, "images": images}))


if __name__ == "__main__":
    main(*sys.argv[1:4])
