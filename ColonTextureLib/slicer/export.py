"""Export from the scene: the files ``colontexture run`` and ``export`` write, from a textured model."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .coordinates import model_to_lps
from .record import centreline_polydata_of, run_report_of
from .shading import normal_map_of

__all__ = ["export_run"]


def export_run(model_node, folder, formats=("vtp", "glb", "obj"), *, texture: str = "mucosa") -> list:
    """Write what ``colontexture run`` and ``export`` write, from a textured model in the scene.

    Parameters
    ----------
    model_node
        A model made by :func:`~ColonTextureLib.slicer.texturing.texture_colon` (this session's, or one
        loaded with a scene).
    folder
        Output folder (made if missing).
    formats
        Any of ``"vtp"`` (``colon.vtp`` and ``centreline.vtp``, LPS), ``"glb"``, ``"obj"``. A model with a
        baked normal map also writes ``normal_map.png``, and its glTF carries it (``normalTexture``).
    texture
        Texture embedded in the glTF / OBJ.

    Returns
    -------
    list of Path
        The files written; ``report.json`` (the run's report, naming every file) is last.
    """
    from ..io import write_polydata  # (imported here: Slicer's start-up stays light)

    if not folder:
        msg = "choose an export folder"
        raise InputError(msg)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    polydata = model_to_lps(model_node)
    files: dict[str, Path] = {}
    if "vtp" in formats:
        files["colon.vtp"] = Path(write_polydata(polydata, folder / "colon.vtp"))
        line = centreline_polydata_of(model_node)
        if line is not None:
            files["centreline.vtp"] = Path(write_polydata(line, folder / "centreline.vtp"))
    relief = normal_map_of(model_node)
    if relief is not None:
        from ..outputs.normal_map import (  # (heavy: SciPy's sparse matrices; Slicer's start-up stays light)
            NORMAL_MAP_NAME,
            write_normal_map,
        )

        files[NORMAL_MAP_NAME] = Path(write_normal_map(relief, folder / NORMAL_MAP_NAME))
    if "glb" in formats:
        from ..outputs.export import write_glb  # (heavy: SciPy; Slicer's start-up stays light)

        files["colon.glb"] = Path(write_glb(polydata, folder / "colon.glb", texture=texture, normal_map=relief))
    if "obj" in formats:
        from ..outputs.export import write_obj  # (heavy: SciPy; Slicer's start-up stays light)

        for path in write_obj(polydata, folder / "colon.obj", texture=texture):
            files[Path(path).name] = Path(path)
    report = run_report_of(model_node)
    written = list(files.values())
    if report is not None:
        report = report.with_outputs(files, by="slicer", base=folder)
        written.append(Path(report.write(folder)))
    return written
