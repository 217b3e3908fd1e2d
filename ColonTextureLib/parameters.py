"""Every number that shapes a result, with its unit and range: :class:`Parameters` and :class:`SegmentationParameters`.

The one source of each parameter's default, unit, range and help: the CLI builds its flags from
these fields (help, unit, choices), the dataclasses check their ranges from them, the Slicer
module's parameter node takes its defaults and slider ranges from them (:func:`default`,
:func:`gui_range`), batch manifests set them by name, and ``report.json`` records them all. This
module imports nothing heavy: Slicer imports it at start-up.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

from .errors import InputError

__all__ = [
    "DEFAULT_MAX_SIZE",
    "DEFAULT_TEXEL_MM",
    "DEPTH_MM",
    "PIXEL_MM",
    "RAY_MM",
    "Interval",
    "Parameters",
    "SegmentationParameters",
    "default",
    "gui_range",
    "param",
    "spec",
]

DEFAULT_TEXEL_MM = 0.25  # the normal map's mm of wall per texel (half a 0.5 mm voxel: no detail of the mask is lost)
DEFAULT_MAX_SIZE = 4096  # the normal map's texels along its longer side (what mobile and web GPUs take)
RAY_MM = 4.0  # the bake's rays reach this far either side of the mesh: the decimated wall cuts bumps up to 3 mm high
PIXEL_MM = 0.5  # the unfolded image's default pixel: mm of wall at the mean circumference
DEPTH_MM = 3.0  # the default depth into the wall over which the unfolded image projects the CT


@dataclass(frozen=True)
class Interval:
    """A range of values, each end closed or open: ``Interval(0, 1, high_open=True)`` is [0, 1)."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    def __contains__(self, value) -> bool:
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return bool(above and below)

    def __str__(self) -> str:
        return f"{'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"


def param(
    default,
    help_text: str,
    unit: str = "",
    choices: Sequence[str] | None = None,
    *,
    bounds: Interval | None = None,
    why: str = "",
    gui: tuple[float, float] | None = None,
):
    """A parameter field: its default, help and unit; ``bounds`` the values the library accepts (``why``
    says why an end is where it is); ``gui`` the part of them a slider offers (default: all of them)."""
    metadata = {"help": help_text, "unit": unit, "choices": choices, "bounds": bounds, "why": why, "gui": gui}
    return field(default=default, metadata=metadata)


def _bounds_problems(values) -> list[str]:
    """A message for every field of a parameters dataclass outside its ``bounds`` or ``choices``."""
    problems = []
    for spec_ in dataclasses.fields(values):
        value, bounds, choices = (
            getattr(values, spec_.name),
            spec_.metadata.get("bounds"),
            spec_.metadata.get("choices"),
        )
        if bounds is not None and value not in bounds:
            unit = f" {spec_.metadata['unit']}" if spec_.metadata.get("unit") else ""
            why = f" ({spec_.metadata['why']})" if spec_.metadata.get("why") else ""
            problems.append(f"{spec_.name} must be in {bounds}{unit}{why}")
        if choices and value not in choices:
            problems.append(f"{spec_.name} must be one of {choices}")
    return problems


@dataclass
class Parameters:
    """Every number that shapes the result, with its unit. All are recorded in ``report.json``."""

    smoothing_iterations: int = param(
        20,
        "windowed-sinc smoothing iterations of the marching-cubes surface (0: none)",
        bounds=Interval(0, 1000),
        gui=(0, 100),
    )
    smoothing_passband: float = param(
        0.01,
        "windowed-sinc pass band, 0 < band < 2 (smaller smooths more)",
        bounds=Interval(0.0, 2.0, low_open=True, high_open=True),
    )
    decimation: float = param(
        0.75,
        "fraction of triangles removed by quadric decimation, 0 <= d < 1",
        bounds=Interval(0.0, 1.0, high_open=True),
        gui=(0.0, 0.95),
    )
    decimation_regularization: float = param(
        0.05, "quadric decimation regularisation against needle triangles (0: off)", bounds=Interval(0.0, 10.0)
    )
    relaxation_iterations: int = param(
        10, "light smoothing iterations after decimation that even out triangles", bounds=Interval(0, 1000)
    )
    surface_grid: int = param(
        0,
        "contour the surface on the mask's grid (1) or on its 2 x 2 x 2 block means (2), where that keeps "
        "the full grid's parts and genus (0: 2 above 3 million lumen voxels, else 1)",
        bounds=Interval(0, 2),
    )
    centreline_grid: int = param(
        0,
        "trace the centreline on a grid this many times coarser (0: 2 above 3 million lumen voxels, else 1)",
        bounds=Interval(0, 4),
    )
    speed_power: float = param(
        2.0,
        "fast-marching speed is the distance map to this power (1: the paper's plain distance)",
        bounds=Interval(0.0, 10.0, low_open=True),
    )
    backtracking: str = param(
        "max-distance",
        "back propagation rule: 'max-distance' (paper) or 'steepest-descent'",
        choices=("max-distance", "steepest-descent"),
    )
    centreline_smoothing_mm: float = param(
        10.0, "moving-average window along the voxel centreline", "mm", bounds=Interval(0.0, 200.0)
    )
    spline_control_spacing_mm: float = param(
        5.0, "spacing of the Catmull-Rom control points", "mm", bounds=Interval(0.5, 100.0)
    )
    centreline_sample_spacing_mm: float = param(
        0.25, "arc-length spacing of the sampled spline", "mm", bounds=Interval(0.01, 10.0)
    )
    extend_ends: bool = param(
        True, "continue the centreline straight from the rectum and caecum points to the end walls"
    )
    endpoint_snap_mm: float = param(
        10.0,
        "an endpoint outside the lumen moves to the nearest lumen voxel within this",
        "mm",
        bounds=Interval(0.0, 100.0),
    )
    laplace_tolerance: float = param(
        1e-6,
        "relative residual at which the Laplace solve stops",
        bounds=Interval(1e-10, 1.0, high_open=True),
        why="smaller is below what double precision reaches",
        gui=(1e-8, 1e-2),
    )
    laplace_solver: str = param(
        "multigrid",
        "Laplace solver: 'multigrid' (conjugate gradients preconditioned by a geometric multigrid V-cycle), "
        "'cg' (cascadic conjugate gradients) or 'amg' (pyamg)",
        choices=("multigrid", "cg", "amg"),
    )
    interpolation_cutoff_mm: float = param(
        2.0,
        "surface voxels within this distance of a vertex give it U, V",
        "mm",
        bounds=Interval(0.0, 50.0, low_open=True),
        gui=(0.5, 10.0),
    )
    interpolation_neighbours: int = param(16, "at most this many surface voxels per vertex", bounds=Interval(1, 1000))
    interpolation_power: float = param(2.0, "inverse-distance weighting exponent", bounds=Interval(0.0, 10.0))
    interpolation: str = param(
        "linear",
        "vertex interpolation: 'linear' (weighted local affine fit) or 'idw' (weighted mean)",
        choices=("linear", "idw"),
    )
    fill_holes: bool = param(True, "fill cavities enclosed by the lumen before meshing")
    keep_handles: bool = param(
        False, "keep the handles where distant stretches of colon touch (default: cut them, genus 0)"
    )
    contact_radius_factor: float = param(
        3.0,
        "neighbouring voxels whose centreline points lie this many local radii apart are a contact",
        bounds=Interval(0.0, 100.0, low_open=True),
    )
    contact_min_jump_mm: float = param(
        20.0, "... and at least this far apart along the centreline", "mm", bounds=Interval(0.0, 10_000.0)
    )
    map_repair: bool = param(True, "re-solve U, V harmonically where the paper's map folds or tears")
    repair_jump_limit: float = param(
        3.0,
        "map repair: largest texture jump per mm of edge (|dV| L, |dU| pi r over the edge length)",
        bounds=Interval(1.0, 1000.0, low_open=True),
        why="1 is an isometric map",
    )

    def __post_init__(self) -> None:
        problems = _bounds_problems(self)
        if self.centreline_grid not in (0, 1, 2, 3, 4):
            problems.append("centreline_grid must be 0 (auto) or 1 to 4")
        if self.surface_grid not in (0, 1, 2):
            problems.append("surface_grid must be 0 (auto), 1 or 2")
        if problems:
            raise InputError(problems[0])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> Parameters:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            msg = f"unknown parameter(s): {', '.join(unknown)}"
            raise InputError(msg)
        return cls(**values)


@dataclass
class SegmentationParameters:
    """The CT front end's parameters (all recorded in ``report.json``)."""

    air_threshold_hu: float = param(-800.0, "air: smoothed CT at or below this", "HU", gui=(-1000.0, -300.0))
    fluid_threshold_hu: float = param(200.0, "tagged fluid: smoothed CT at or above this", "HU", gui=(50.0, 1500.0))
    fluid_low_hu: float = param(
        100.0, "tagged fluid grows from voxels above fluid_threshold_hu into connected voxels above this", "HU"
    )
    wall_hu: float = param(40.0, "the colon wall's HU, from which a pool's edge is measured", "HU")
    fluid_edge_fraction: float = param(
        0.42, "a pool's edge against the wall: this share of the way from wall_hu to the fluid nearby"
    )
    air_edge_fraction: float = param(
        0.5, "the lumen's edge against the wall where air is nearby: this share of the way from wall_hu to that air"
    )
    diffusion_iterations: int = param(3, "curvature anisotropic diffusion iterations (0: none)")
    diffusion_conductance: float = param(1.5, "curvature anisotropic diffusion conductance")
    interface_gap_mm: float = param(5.0, "thickest air-fluid partial-volume layer the vertical filter merges", "mm")
    body_threshold_hu: float = param(-500.0, "outside air and body are told apart at this level", "HU")
    lung_mean_hu: float = param(-930.0, "air components whose mean is above this are lung, not bowel gas", "HU")
    point_snap_mm: float = param(10.0, "a point outside the lumen candidates snaps to one within this", "mm")
    fluid_level_fraction: float = param(
        0.5, "fluid joins the colon when this share of its top surface, or of its contact with colon air, has air above"
    )
    bridge_radius_mm: float = param(3.0, "radius of the tube that joins colon parts split by a collapsed segment", "mm")
    max_bridge_mm: float = param(60.0, "longest gap between colon parts that is bridged", "mm")

    def __post_init__(self) -> None:
        if not self.air_threshold_hu < self.wall_hu < self.fluid_low_hu <= self.fluid_threshold_hu:
            msg = "thresholds must satisfy air_threshold_hu < wall_hu < fluid_low_hu <= fluid_threshold_hu"
            raise InputError(msg)
        if self.diffusion_iterations < 0 or self.interface_gap_mm < 0 or self.point_snap_mm < 0:
            msg = "diffusion_iterations, interface_gap_mm and point_snap_mm must be >= 0"
            raise InputError(msg)
        if not (0.0 < self.fluid_edge_fraction < 1.0 and 0.0 < self.air_edge_fraction < 1.0):
            msg = "fluid_edge_fraction and air_edge_fraction must be between 0 and 1"
            raise InputError(msg)
        if self.diffusion_conductance <= 0:
            msg = "diffusion_conductance must be > 0"
            raise InputError(msg)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def spec(name: str) -> dataclasses.Field:
    """The field of :class:`Parameters` or :class:`SegmentationParameters` called ``name``."""
    for kind in (Parameters, SegmentationParameters):
        for found in dataclasses.fields(kind):
            if found.name == name:
                return found
    msg = f"unknown parameter: {name}"
    raise KeyError(msg)


def default(name: str):
    """A parameter's default value."""
    return spec(name).default


def gui_range(name: str) -> tuple[float, float]:
    """The closed range a slider or spin box offers for a parameter: its ``gui`` range, else its bounds."""
    found = spec(name)
    if found.metadata.get("gui") is not None:
        return found.metadata["gui"]
    bounds = found.metadata.get("bounds")
    if bounds is None:
        msg = f"parameter {name} has no range"
        raise KeyError(msg)
    return (bounds.low, bounds.high)


def _cell(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float) and value < 0:
        return f"−{-value:g}"
    return f"{value:g}" if isinstance(value, float) else str(value)


def markdown_table() -> str:
    """The parameters page's table (``docs/user/parameters.md``), from the fields themselves."""
    rows = [
        "| parameter | default | unit | accepted | Slicer offers | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for kind, prefix in ((Parameters, ""), (SegmentationParameters, "CT: ")):
        for found in dataclasses.fields(kind):
            metadata = found.metadata
            bounds = metadata.get("bounds")
            accepted = str(bounds) if bounds is not None else ", ".join(metadata.get("choices") or ())
            gui = metadata.get("gui")
            offers = f"{_cell(gui[0])} to {_cell(gui[1])}" if gui else ""
            rows.append(
                f"| `{found.name}` | {_cell(found.default)} | {metadata['unit']} | {accepted} | {offers} "
                f"| {prefix}{metadata['help']} |"
            )
    return "\n".join(rows) + "\n"
