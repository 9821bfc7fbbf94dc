"""Formats ingest converts to binary glTF before it parses them (FBX, Collada, .blend, 3DS, USD/USDZ),
the converters that do it, and the formats it knows but cannot read.

A :class:`Converter` is an optional backend, declared like the model backends: the modules or
executables it ``requires`` and the ``install`` line that brings them. :func:`converter_for` picks the
first converter available here for a suffix (the order of :data:`CONVERTERS` is the measured
preference, see docs/formats.md); without one, the file's row is ``unsupported_format`` with the
install line.

A conversion runs in a child process of the ingest worker (:func:`convert`): it inherits the
worker's memory cap (``RLIMIT_DATA``, ``runner.memory_mb``) and gets its own wall-clock limit
(``ingest.convert_timeout_s``) and memory cap (``ingest.convert_memory_mb``), and it dies with the
worker (a worker killed for ``runner.timeout_s`` takes its converter along). It sees a staging
folder holding copies of the source file and the sidecars the scan allowed, nothing else. A crash,
a non-zero exit, a hang or an allocation past the cap is that file's failed row
(``convert_failed`` / ``convert_timeout``), with the converter's last words.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from stages.base import StageFailure, missing_modules
from stages.convert.glb import embed_images

#: Reason code of a file whose format ingest does not read (and no installed converter reads).
UNSUPPORTED = "unsupported_format"
#: Reason codes of a conversion that failed or ran past ``ingest.convert_timeout_s``.
CONVERT_FAILED, CONVERT_TIMEOUT = "convert_failed", "convert_timeout"
#: What a converter prints when an allocation failed (its memory cap, or the worker's).
OOM_MARKS = ("MemoryError", "bad_alloc", "Cannot allocate memory", "failed to map segment", "out of memory")
#: Most characters of a converter's output kept in a failed row's message.
ERROR_TAIL = 1500
#: Name of the converted file in the asset's ``source/`` folder (next to the original).
CONVERTED_SUFFIX = ".converted.glb"
FORMATS_INSTALL = "pip install 'volsurf[formats]'"

#: 3D formats volsurf knows and no converter here reads: their rows name the format and the way out.
KNOWN_UNSUPPORTED = {
    ".max": "3ds Max scene (proprietary; export FBX or glTF from 3ds Max)",
    ".ma": "Maya ASCII scene (export FBX or glTF from Maya)",
    ".mb": "Maya binary scene (export FBX or glTF from Maya)",
    ".c4d": "Cinema 4D scene (export FBX or glTF from Cinema 4D)",
    ".skp": "SketchUp model (export Collada or glTF from SketchUp)",
    ".lwo": "LightWave object",
    ".lws": "LightWave scene",
    ".3dm": "Rhino model",
    ".abc": "Alembic cache",
    ".x3d": "X3D scene",
    ".wrl": "VRML scene",
    ".vrml": "VRML scene",
    ".x": "DirectX mesh",
    ".dxf": "AutoCAD DXF",
    ".ifc": "IFC building model",
    ".step": "STEP CAD model (tessellate it first)",
    ".stp": "STEP CAD model (tessellate it first)",
    ".iges": "IGES CAD model (tessellate it first)",
    ".igs": "IGES CAD model (tessellate it first)",
    ".vox": "MagicaVoxel model",
    ".ztl": "ZBrush tool",
    ".spp": "Substance Painter project",
    ".unitypackage": "Unity package (an archive: unpack it)",
    ".zip": "archive (unpack it into the source folder)",
    ".rar": "archive (unpack it into the source folder)",
    ".7z": "archive (unpack it into the source folder)",
}


@dataclass(frozen=True)
class Converter:
    """A way to turn some formats into a GLB.

    Attributes
    ----------
    name : str
    suffixes : tuple of str
      Lower-case suffixes it converts.
    requires : tuple of str
      Python modules it imports (found without importing them).
    executables : tuple of str
      Programs it runs (found on ``PATH``).
    install : str
      What to run to get it.
    version : callable () -> str
      Its version, recorded on each row it made (and part of the asset's id).
    command : callable (src, dst, root) -> list of str
      The child process converting ``src`` to ``dst`` inside staging folder ``root``.
    report : callable (stdout) -> dict
      ``warnings`` (list of str) and whatever else the converter says about one run.
    """

    name: str
    suffixes: tuple
    requires: tuple
    executables: tuple
    install: str
    version: Callable[[], str]
    command: Callable[[str, str, str], list]
    report: Callable[[str], dict]

    def missing(self) -> list[str]:
        """The modules and programs it needs that are not here."""
        return missing_modules(self.requires) + [e for e in self.executables if shutil.which(e) is None]


def _bpy_version() -> str:
    from importlib.metadata import version

    return version("bpy")


def _blender_command(src: str, dst: str, root: str) -> list:
    return [sys.executable, str(Path(__file__).with_name("blender_job.py")), src, dst, root]


def _last_json(stdout: str) -> dict:
    for line in reversed(stdout.splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                break
    return {"warnings": []}


def _assimp_version() -> str:
    out = subprocess.run(["assimp", "version"], capture_output=True, text=True, timeout=30).stdout
    for line in out.splitlines():  # "Version 5.2 -debug -shared -st (GIT commit 0)"
        words = line.split()
        if len(words) >= 2 and words[0] == "Version":
            return words[1]
    return "unknown"


def _assimp_command(src: str, dst: str, root: str) -> list:
    return ["assimp", "export", src, dst, "-fglb2"]


#: The converters, in order of preference (docs/formats.md has the measurements behind it): Collada by Assimp
#: (as faithful as Blender on the measured files, 10-20x faster, and Blender 5 drops Collada), by Blender
#: where Assimp is absent; FBX, .blend and USD by Blender only (Assimp gets FBX units wrong); 3DS by Assimp.
CONVERTERS = (
    Converter(
        name="assimp",
        suffixes=(".3ds", ".dae"),
        requires=(),
        executables=("assimp",),
        install="apt-get install assimp-utils (the Open Asset Import Library's command line)",
        version=_assimp_version,
        command=_assimp_command,
        report=lambda stdout: {"warnings": []},
    ),
    Converter(
        name="blender",
        suffixes=(".fbx", ".blend", ".dae", ".usd", ".usda", ".usdc", ".usdz"),
        requires=("bpy",),
        executables=(),
        install=f"{FORMATS_INSTALL} (Blender 4.2-4.5 as a module, Python 3.11; "
        "or pip install --no-deps 'bpy>=4.2,<5' to keep numpy 2)",
        version=_bpy_version,
        command=_blender_command,
        report=_last_json,
    ),
)
#: Every suffix some converter reads.
CONVERTED_SUFFIXES = tuple(sorted({s for c in CONVERTERS for s in c.suffixes}))


@functools.cache
def converter_for(suffix: str) -> tuple[Converter, str] | None:
    """The first converter available here for ``suffix`` and its version, or None."""
    for c in CONVERTERS:
        if suffix in c.suffixes and not c.missing():
            try:
                return c, c.version()
            except Exception:  # noqa: BLE001 - a converter that cannot say its version is not usable
                continue
    return None


def unsupported_message(suffix: str) -> str:
    """Why a file with ``suffix`` gets an ``unsupported_format`` row, and what to do about it."""
    shown = suffix or "(no suffix)"
    if suffix in CONVERTED_SUFFIXES:
        ways = [f"{c.name}: {c.install}" for c in CONVERTERS if suffix in c.suffixes]
        return f"{shown} is converted to GLB by a converter that is not installed here; install one of: " + "; ".join(
            ways
        )
    if suffix in KNOWN_UNSUPPORTED:
        return f"{shown}: {KNOWN_UNSUPPORTED[suffix]}; no converter reads it"
    return f"{shown}: not a mesh format volsurf reads or converts (see docs/formats.md)"


def _child_setup(memory_mb: int) -> Callable[[], None]:
    def setup():  # in the child, before exec
        import ctypes
        import resource

        try:  # PR_SET_PDEATHSIG: die with the worker (a worker killed for its timeout takes us along)
            ctypes.CDLL(None).prctl(1, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
        if memory_mb > 0:
            cap = memory_mb << 20
            soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
            if soft != resource.RLIM_INFINITY:
                cap = min(cap, soft)
            resource.setrlimit(resource.RLIMIT_DATA, (cap, hard if hard == resource.RLIM_INFINITY else min(cap, hard)))

    return setup


def convert(
    root: Path, files: list[str], converter: Converter, timeout_s: float, memory_mb: int, read=None
) -> tuple[bytes, dict]:
    """Convert ``files[0]`` (relative to ``root``; ``files[1:]`` its allowed sidecars) to GLB bytes.

    The files are written into a fresh staging folder with their relative layout, so the converter
    can resolve the names the file holds against them and against nothing else. Their bytes come from
    ``read(rel) -> bytes | None`` (ingest passes its checked reader: a file changed or swapped for a
    link since the scan raises ``source_changed`` before the converter starts; None leaves a file out,
    a texture over the pixel budget); default: plain reads, for files made by hand.

    Returns
    -------
    glb : bytes
    report : dict
      ``warnings`` (list of str) and the converter's own fields.

    Raises
    ------
    StageFailure
      ``convert_timeout`` past ``timeout_s``; ``convert_failed`` on a non-zero exit, a crash, an
      allocation past ``memory_mb`` or no output.
    """
    with tempfile.TemporaryDirectory(prefix="volsurf-convert-") as tmp:
        stage = Path(tmp) / "src"
        base = os.path.commonpath([os.path.dirname(f) or "." for f in files]) if len(files) > 1 else ""
        base = "" if base == "." else base
        for rel in files:
            data = (root / rel).read_bytes() if read is None else read(rel)
            if data is None:
                continue
            dst = stage / os.path.relpath(rel, base or ".")
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(data)  # not an artifact: the converter's private copy, in a temporary folder
        src = stage / os.path.relpath(files[0], base or ".")
        out = Path(tmp) / "out.glb"
        cmd = converter.command(str(src), str(out), str(stage))
        env = {**os.environ, "PYTHONNOUSERSITE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
        proc = subprocess.Popen(
            cmd,
            cwd=stage,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
            preexec_fn=_child_setup(memory_mb),
        )
        try:
            stdout, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise StageFailure(
                CONVERT_TIMEOUT, f"{converter.name} ran past ingest.convert_timeout_s={timeout_s:g} s"
            ) from None
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        text = stdout.decode("utf-8", "replace")
        if proc.returncode != 0 or not out.is_file() or out.stat().st_size == 0:
            how = f"killed by signal {-proc.returncode}" if proc.returncode < 0 else f"exit {proc.returncode}"
            if proc.returncode == 0:
                how = "no output written"
            if any(m in text for m in OOM_MARKS):
                how += f" (out of memory: ingest.convert_memory_mb={memory_mb})"
            lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
            last = lines[-1][:300] if lines else "no output"
            raise StageFailure(CONVERT_FAILED, f"{converter.name}: {how}: {last}\n{text.strip()[-ERROR_TAIL:]}")
        report = converter.report(text)
        glb, _ = embed_images(out.read_bytes(), src, stage)  # external images the staging folder holds
        return glb, report
