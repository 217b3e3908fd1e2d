"""Every number that shapes a result, with its unit: the pipeline's :class:`Parameters`.

The CLI builds its flags from these fields (help, unit, choices), batch manifests and the Slicer
module set them by name, and ``report.json`` records them all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

from .errors import InputError

__all__ = ["Parameters", "param"]


def param(default, help_text: str, unit: str = "", choices: Sequence[str] | None = None):
    return field(default=default, metadata={"help": help_text, "unit": unit, "choices": choices})


@dataclass
class Parameters:
    """Every number that shapes the result, with its unit. All are recorded in ``report.json``."""

    smoothing_iterations: int = param(20, "windowed-sinc smoothing iterations of the marching-cubes surface (0: none)")
    smoothing_passband: float = param(0.01, "windowed-sinc pass band, 0 < band < 2 (smaller smooths more)")
    decimation: float = param(0.75, "fraction of triangles removed by quadric decimation, 0 <= d < 1")
    decimation_regularization: float = param(
        0.05, "quadric decimation regularisation against needle triangles (0: off)"
    )
    relaxation_iterations: int = param(10, "light smoothing iterations after decimation that even out triangles")
    surface_grid: int = param(
        0,
        "contour the surface on the mask's grid (1) or on its 2 x 2 x 2 block means (2), where that keeps "
        "the full grid's parts and genus (0: 2 above 3 million lumen voxels, else 1)",
    )
    centreline_grid: int = param(
        0, "trace the centreline on a grid this many times coarser (0: 2 above 3 million lumen voxels, else 1)"
    )
    speed_power: float = param(
        2.0, "fast-marching speed is the distance map to this power (1: the paper's plain distance)"
    )
    backtracking: str = param(
        "max-distance",
        "back propagation rule: 'max-distance' (paper) or 'steepest-descent'",
        choices=("max-distance", "steepest-descent"),
    )
    centreline_smoothing_mm: float = param(10.0, "moving-average window along the voxel centreline", "mm")
    spline_control_spacing_mm: float = param(5.0, "spacing of the Catmull-Rom control points", "mm")
    centreline_sample_spacing_mm: float = param(0.25, "arc-length spacing of the sampled spline", "mm")
    extend_ends: bool = param(
        True, "continue the centreline straight from the rectum and caecum points to the end walls"
    )
    endpoint_snap_mm: float = param(
        10.0, "an endpoint outside the lumen moves to the nearest lumen voxel within this", "mm"
    )
    laplace_tolerance: float = param(1e-6, "relative residual at which the Laplace solve stops")
    laplace_solver: str = param(
        "multigrid",
        "Laplace solver: 'multigrid' (conjugate gradients preconditioned by a geometric multigrid V-cycle), "
        "'cg' (cascadic conjugate gradients) or 'amg' (pyamg)",
        choices=("multigrid", "cg", "amg"),
    )
    interpolation_cutoff_mm: float = param(2.0, "surface voxels within this distance of a vertex give it U, V", "mm")
    interpolation_neighbours: int = param(16, "at most this many surface voxels per vertex")
    interpolation_power: float = param(2.0, "inverse-distance weighting exponent")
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
        3.0, "neighbouring voxels whose centreline points lie this many local radii apart are a contact"
    )
    contact_min_jump_mm: float = param(20.0, "... and at least this far apart along the centreline", "mm")
    map_repair: bool = param(True, "re-solve U, V harmonically where the paper's map folds or tears")
    repair_jump_limit: float = param(
        3.0, "map repair: largest texture jump per mm of edge (|dV| L, |dU| pi r over the edge length)"
    )

    def __post_init__(self) -> None:
        checks = [  # ranges a colon can use: beyond them a run fails late or never ends
            (0 <= self.smoothing_iterations <= 1000, "smoothing_iterations must be in 0-1000"),
            (0.0 < self.smoothing_passband < 2.0, "smoothing_passband must be in (0, 2)"),
            (0.0 <= self.decimation < 1.0, "decimation must be in [0, 1)"),
            (0 <= self.decimation_regularization <= 10, "decimation_regularization must be in 0-10"),
            (0 <= self.relaxation_iterations <= 1000, "relaxation_iterations must be in 0-1000"),
            (self.centreline_grid in (0, 1, 2, 3, 4), "centreline_grid must be 0 (auto) or 1 to 4"),
            (self.surface_grid in (0, 1, 2), "surface_grid must be 0 (auto), 1 or 2"),
            (0 < self.speed_power <= 10, "speed_power must be in (0, 10]"),
            (0 <= self.centreline_smoothing_mm <= 200, "centreline_smoothing_mm must be in 0-200 mm"),
            (0.5 <= self.spline_control_spacing_mm <= 100, "spline_control_spacing_mm must be in 0.5-100 mm"),
            (0.01 <= self.centreline_sample_spacing_mm <= 10, "centreline_sample_spacing_mm must be in 0.01-10 mm"),
            (0 <= self.endpoint_snap_mm <= 100, "endpoint_snap_mm must be in 0-100 mm"),
            (
                1e-10 <= self.laplace_tolerance < 1.0,
                "laplace_tolerance must be in [1e-10, 1) (smaller is below what double precision reaches)",
            ),
            (0 < self.interpolation_cutoff_mm <= 50, "interpolation_cutoff_mm must be in (0, 50] mm"),
            (1 <= self.interpolation_neighbours <= 1000, "interpolation_neighbours must be in 1-1000"),
            (0 <= self.interpolation_power <= 10, "interpolation_power must be in 0-10"),
            (0 < self.contact_radius_factor <= 100, "contact_radius_factor must be in (0, 100]"),
            (0 <= self.contact_min_jump_mm <= 10_000, "contact_min_jump_mm must be in 0-10000 mm"),
            (1 < self.repair_jump_limit <= 1000, "repair_jump_limit must be in (1, 1000] (1 is an isometric map)"),
        ]
        checks += [
            (
                getattr(self, spec.name) in spec.metadata["choices"],
                f"{spec.name} must be one of {spec.metadata['choices']}",
            )
            for spec in dataclasses.fields(self)
            if spec.metadata.get("choices")
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(message)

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
