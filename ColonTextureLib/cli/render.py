"""``colontexture render``: a run's colon.vtp rendered off screen to a PNG."""

from __future__ import annotations

import argparse

from ..errors import InputError
from ..outputs import METHODS, USER_TEXTURES, VIEWS
from .common import RUN_FOLDER_HELP, check_command_outputs, path

COMMANDS = ("render",)

ENDOSCOPIC_NEEDS_CENTRELINE = "which the endoscopic view needs"


def add_parser(subparsers) -> None:
    """The ``render`` command's options: the shading, the texture, the view and the image size."""
    render = subparsers.add_parser(
        "render",
        help="render a run's colon.vtp off screen to a PNG",
        description="Render DIR/colon.vtp with the two-texture shading (or another method).",
    )
    render.add_argument("dir", type=path, help=RUN_FOLDER_HELP)
    render.add_argument("--png", required=True, type=path, metavar="FILE", help="output PNG")
    render.add_argument(
        "--method",
        default="two-texture",
        choices=METHODS,
        help="shading: the paper's two textures, the seam-free single texture, or a baseline",
    )
    render.add_argument("--texture", default="mucosa", choices=USER_TEXTURES)
    render.add_argument("--view", default="outside", choices=VIEWS)
    render.add_argument("--v", type=float, default=0.3, help="endoscopic camera position along the colon, 0..1")
    render.add_argument("--size", nargs=2, type=int, default=(800, 600), metavar=("W", "H"))
    render.add_argument(
        "--normal-map", action="store_true", help="shade with the run's baked DIR/normal_map.png (see 'bake')"
    )


def run(args: argparse.Namespace) -> int:
    """Render the run's surface to ``--png``."""
    from ..outputs.render import render_png  # (heavy: VTK rendering)
    from ..runfolder import RunFolder  # (imported here: --help stays fast)
    from ..targets import Output  # (imported here: --help stays fast)

    if not 0.0 <= args.v <= 1.0:
        msg = f"--v must be between 0 and 1, got {args.v}"
        raise InputError(msg)
    if min(args.size) < 16 or max(args.size) > 8192:
        msg = f"--size must be between 16 and 8192 pixels, got {args.size}"
        raise InputError(msg)
    check_command_outputs(args.dir, [Output(args.png, "--png")])
    folder = RunFolder(args.dir)
    surface = folder.surface()
    line = folder.centreline(ENDOSCOPIC_NEEDS_CENTRELINE) if args.view == "endoscopic" else None
    normals = folder.normal_map() if args.normal_map else None
    args.png.parent.mkdir(parents=True, exist_ok=True)
    render_png(
        surface,
        args.png,
        method=args.method,
        texture=args.texture,
        view=args.view,
        v=args.v,
        size=tuple(args.size),
        centreline=line,
        normal_map=normals,
    )
    return 0
