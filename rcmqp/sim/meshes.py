"""Visual meshes in a form MuJoCo reads: STL and OBJ as they are, other formats (the Panda's COLLADA .dae files)
converted once with trimesh into one binary STL per colour, kept in a cache folder (docs/simulation.md)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from rcmqp.exceptions import InvalidInputError

READABLE_BY_MUJOCO = (".stl", ".obj")
CONVERTER_VERSION = "2"
"""Part of the cache key: bump it when the conversion changes."""


@dataclass(frozen=True)
class MeshPart:
    """One mesh file MuJoCo can load and the colour (rgba in [0, 1]) it is drawn in, or None."""

    path: Path
    rgba: tuple[float, float, float, float] | None


def mesh_parts(path: Path) -> list[MeshPart]:
    """The parts MuJoCo draws for the mesh file ``path`` (converted if needed, cached in ``$RCMQP_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/rcmqp``, else ``~/.cache/rcmqp``)."""
    if path.suffix.lower() in READABLE_BY_MUJOCO:
        return [MeshPart(path, None)]
    digest = hashlib.sha256(path.read_bytes() + CONVERTER_VERSION.encode()).hexdigest()[:16]
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    folder = Path(os.environ.get("RCMQP_CACHE_DIR") or Path(base) / "rcmqp") / "meshes" / f"{path.stem}-{digest}"
    manifest = folder / "parts.json"
    if not manifest.is_file():
        _convert(path, folder)
    entries = json.loads(manifest.read_text())
    return [MeshPart(folder / e["file"], tuple(e["rgba"])) for e in entries]


def _convert(path: Path, folder: Path) -> None:
    """Split ``path`` by colour into STL files in ``folder`` with a ``parts.json`` manifest; written
    into a temporary folder first and renamed, so a half-written cache never appears."""
    import trimesh

    try:
        scene = trimesh.load(str(path), force="scene")
    except Exception as err:  # trimesh raises many kinds, depending on the format's reader
        raise InvalidInputError(f"cannot read mesh {path}: {err}") from err
    by_colour: dict[tuple[int, ...], list] = {}
    for mesh in scene.dump():
        visual = mesh.visual
        material = getattr(visual, "material", None)
        colour = material.main_color if material is not None else visual.main_color
        by_colour.setdefault(tuple(int(c) for c in colour), []).append(mesh)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    tmp.mkdir(exist_ok=True)
    entries = []
    for k, (colour, meshes) in enumerate(sorted(by_colour.items())):
        merged = trimesh.util.concatenate(meshes)
        name = f"part{k}.stl"
        (tmp / name).write_bytes(trimesh.exchange.stl.export_stl(merged))
        entries.append({"file": name, "rgba": [c / 255.0 for c in colour]})
    (tmp / "parts.json").write_text(json.dumps(entries))
    try:
        os.replace(tmp, folder)
    except OSError:  # another process converted the same file meanwhile: keep its result
        shutil.rmtree(tmp)
