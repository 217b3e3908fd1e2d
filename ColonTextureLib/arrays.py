"""Small NumPy and VTK helpers that several stages share (one copy of each).

Masks are ``[z, y, x]`` boolean (or 0/1) arrays; points are ``(N, 3)`` LPS mm.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import vtk
from scipy import ndimage
from vtk.util import numpy_support

from .geometry import ImageGeometry

__all__ = [
    "Threads",
    "add_point_array",
    "border_has_zero",
    "boundary_voxels",
    "component_counts",
    "crop",
    "dilate",
    "erode",
    "fill_holes",
    "flat_nonzero",
    "in_labels",
    "label_components",
    "looks_binary",
    "nearest_voxel_within",
    "polydata_points",
    "polydata_triangles",
    "return_free_memory",
    "triangle_cells",
    "unique",
    "unique_rows",
    "worker_threads",
    "wrap",
]


def wrap(difference: np.ndarray, period: float) -> np.ndarray:
    """A difference of circular values (U has period 2) wrapped into ``[-period/2, period/2)``.

    For a power-of-two period (U's 2, V's 1) ``x - period floor(x / period)`` is exact, and equals
    ``np.mod``, which is several times slower (the map repair wraps millions of edges 36 times).
    """
    shifted = np.asarray(difference) + 0.5 * period
    mantissa, _ = math.frexp(period)
    if mantissa != 0.5 or shifted.dtype.kind != "f" or shifted.ndim == 0:  # NumPy's exact remainder
        return np.mod(shifted, period) - 0.5 * period
    turns = np.multiply(shifted, 1.0 / period)
    np.floor(turns, out=turns)
    turns *= period
    shifted -= turns
    shifted -= 0.5 * period
    return shifted


NONZERO_CHUNK_VOXELS = 1 << 22  # voxels compared at a time by flat_nonzero (a 4 MB boolean chunk, in cache)


def flat_nonzero(mask: np.ndarray) -> np.ndarray:
    """``np.flatnonzero(mask)`` of a grid of any type, by boolean chunks.

    NumPy finds the nonzero elements of a ``bool`` array several times faster than of ``uint8``
    ones, so other types are compared with 0
    a chunk at a time: the boolean speed without a boolean copy of the grid.

    Examples
    --------
    >>> flat_nonzero(np.array([[0, 3], [0, 1]], np.uint8)).tolist()
    [1, 3]
    """
    flat = np.asarray(mask).reshape(-1)
    if flat.dtype == bool:
        return np.flatnonzero(flat)
    step = NONZERO_CHUNK_VOXELS
    parts = [np.flatnonzero(flat[start : start + step] != 0) + start for start in range(0, flat.size, step)]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.intp)


def unique(
    values: np.ndarray, *, return_index: bool = False, return_inverse: bool = False, return_counts: bool = False
):
    """``np.unique`` of a flattened array, by one sort.

    NumPy 2.4's ``np.unique`` takes far longer than a sort on millions of distinct integers; this
    gives the same sorted values, and ``return_index``
    (first occurrence), ``return_inverse`` and ``return_counts`` as ``np.unique`` does.

    Examples
    --------
    >>> unique(np.array([3, 1, 3, 2]), return_index=True, return_inverse=True, return_counts=True)
    (array([1, 2, 3]), array([1, 3, 0]), array([2, 0, 2, 1]), array([1, 1, 2]))
    """
    values = np.asarray(values).reshape(-1)
    extras = return_index or return_inverse
    order = np.argsort(values, kind="stable") if extras else None
    ordered = values[order] if extras else np.sort(values)
    starts = np.ones(ordered.size, dtype=bool)
    if ordered.size:
        starts[1:] = ordered[1:] != ordered[:-1]
        if np.issubdtype(ordered.dtype, np.floating):  # NaNs collapse into one, as np.unique does
            nan = np.isnan(ordered)
            starts[1:] &= ~(nan[1:] & nan[:-1])
    result = [ordered[starts]]
    if return_index:
        result.append(order[starts])
    if return_inverse:
        inverse = np.empty(values.size, dtype=np.intp)
        inverse[order] = np.cumsum(starts) - 1
        result.append(inverse)
    if return_counts:
        result.append(np.diff(np.append(np.flatnonzero(starts), ordered.size)))
    return result[0] if len(result) == 1 else tuple(result)


def unique_rows(pairs: np.ndarray, *, return_counts: bool = False):
    """``np.unique(pairs, axis=0)`` for ``(N, 2)`` non-negative integers: one int64 key per row and
    :func:`unique` (sorting rows as records is many times slower); the same rows in the same order."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    base = int(pairs.max()) + 1 if pairs.size else 1
    found = unique(pairs[:, 0] * base + pairs[:, 1], return_counts=return_counts)
    keys, counts = found if return_counts else (found, None)
    rows = np.stack([keys // base, keys % base], axis=1)
    return (rows, counts) if return_counts else rows


def looks_binary(array: np.ndarray) -> bool:
    """A segmentation rather than a CT: at most two values, none negative (a sample of the slices)."""
    values = unique(np.asarray(array)[:: max(1, array.shape[0] // 16)])
    return values.size <= 2 and values.min() >= 0


def _morphology(mask: np.ndarray, voxels: int, *, cube: bool, grow: bool) -> np.ndarray:
    mask = np.asarray(mask, dtype=bool)
    if voxels <= 0:
        return mask
    # only the mask's bounding box (grown by the reach when growing) can change: work there
    along = [mask.any(axis=tuple(a for a in range(3) if a != axis)) for axis in range(3)]
    if not along[0].any():
        return np.zeros_like(mask)
    reach = voxels if grow else 0
    box = tuple(
        slice(max(int(np.argmax(a)) - reach, 0), min(len(a) - int(np.argmax(a[::-1])) + reach, len(a))) for a in along
    )
    if all(b.stop - b.start == n for b, n in zip(box, mask.shape)):
        return _morphology_passes(mask, voxels, cube=cube, grow=grow)
    out = np.zeros_like(mask)
    out[box] = _morphology_passes(mask[box], voxels, cube=cube, grow=grow)
    return out


def _morphology_passes(mask: np.ndarray, voxels: int, *, cube: bool, grow: bool) -> np.ndarray:
    out = mask
    for _ in range(voxels):
        source = out
        out = source.copy()
        for axis in range(3):
            ahead = [slice(None)] * 3
            behind = [slice(None)] * 3
            ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
            step = source if not cube else out.copy()  # a cube is three separable passes; a cross one
            if grow:
                out[tuple(ahead)] |= step[tuple(behind)]
                out[tuple(behind)] |= step[tuple(ahead)]
            else:
                out[tuple(ahead)] &= step[tuple(behind)]
                out[tuple(behind)] &= step[tuple(ahead)]
                edge = [slice(None)] * 3
                for end in (0, -1):  # outside the array counts as background
                    edge[axis] = end
                    out[tuple(edge)] = False
    return out


def dilate(mask: np.ndarray, voxels: int = 1, *, cube: bool = False) -> np.ndarray:
    """``mask`` grown by ``voxels``: by face neighbours (a cross, as ``scipy.ndimage.binary_dilation``
    with its default structure and ``iterations``), or with ``cube`` by all 26 neighbours. The same
    answer as SciPy's, 5-15 times faster on large volumes (shifted boolean views, no structure scan).

    Examples
    --------
    >>> import numpy as np
    >>> int(dilate(np.pad(np.ones((1, 1, 1), bool), 2), 1, cube=True).sum())
    27
    """
    return _morphology(mask, voxels, cube=cube, grow=True)


def erode(mask: np.ndarray, voxels: int = 1, *, cube: bool = False) -> np.ndarray:
    """``mask`` shrunk by ``voxels`` (cross or ``cube`` neighbourhood; outside the array counts as
    background, as in ``scipy.ndimage.binary_erosion``).

    Examples
    --------
    >>> import numpy as np
    >>> int(erode(np.pad(np.ones((3, 3, 3), bool), 1), 1, cube=True).sum())
    1
    """
    return _morphology(mask, voxels, cube=cube, grow=False)


def boundary_voxels(mask: np.ndarray) -> np.ndarray:
    """``(N, 3)`` indices of the mask's voxels that have a face neighbour outside it."""
    mask = np.asarray(mask) != 0
    return np.argwhere(mask & ~ndimage.binary_erosion(mask))


class _ImageBuffer:
    """Exposes a SimpleITK image's buffer to NumPy and keeps the image alive for as long as the array
    (``sitk.GetArrayViewFromImage`` does not: a view of a freed image reads freed memory)."""

    def __init__(self, image) -> None:
        import SimpleITK as sitk  # (heavy: SimpleITK; arrays' importers need not load it)

        self._image = image
        self.__array_interface__ = sitk.GetArrayViewFromImage(image).__array_interface__


def label_components(mask: np.ndarray, *, fully_connected: bool = False) -> tuple[np.ndarray, int]:
    """Face-connected components of ``mask`` (with ``fully_connected``, voxels sharing an edge or a
    corner connect too): ``uint32`` labels ``1 .. count`` and ``count``.

    The components are numbered as ``scipy.ndimage.label`` numbers them (by their first voxel in
    C order; the labels are equal voxel for voxel, with its 3 x 3 x 3 structure where fully
    connected), by ITK's multi-threaded run-length filter, faster than ndimage's on a colon-sized
    mask.

    Examples
    --------
    >>> import numpy as np
    >>> labels, count = label_components(np.array([[[1, 0, 1, 1]]]))
    >>> labels.tolist(), count
    ([[[1, 0, 2, 2]]], 2)
    """
    import SimpleITK as sitk  # (heavy: SimpleITK; arrays' importers need not load it)

    mask = np.asarray(mask)
    if mask.dtype == bool:
        mask = mask.view(np.uint8)
    elif mask.dtype != np.uint8:  # (ITK takes every nonzero voxel as foreground)
        mask = (mask != 0).view(np.uint8)
    components = sitk.ConnectedComponentImageFilter()
    components.SetFullyConnected(fully_connected)
    image = components.Execute(sitk.GetImageFromArray(mask))
    return np.asarray(_ImageBuffer(image)), int(components.GetObjectCount())


def component_counts(mask: np.ndarray, *, foreground: bool = True, background: bool = True) -> tuple[int, int]:
    """The numbers of face-connected parts of the nonzero voxels of ``mask`` and of its zero
    voxels, with no label grid made (``foreground=False`` or ``background=False``: that one is not
    counted, 0).

    ITK's run-length ``BinaryImageToLabelMap`` holds each part as its runs along x, and the two
    counts run side by side on one image (SimpleITK releases the GIL), in less time than one
    :func:`label_components`, whose uint32 grid is four bytes of fresh memory a voxel. The counts equal
    :func:`label_components`' (tested), so a mask of one part needs no labelling at all.

    Examples
    --------
    >>> import numpy as np
    >>> component_counts(np.array([[[1, 0, 1, 1, 0]]]))
    (2, 2)
    """
    import SimpleITK as sitk  # (heavy: SimpleITK; arrays' importers need not load it)

    mask = np.asarray(mask)
    if mask.size == 0:  # (no voxel, no part: ITK takes no empty image)
        return 0, 0
    if mask.dtype == bool:
        mask = mask.view(np.uint8)
    elif mask.dtype != np.uint8 or (foreground and int(mask.max()) > 1):
        mask = (mask != 0).view(np.uint8)  # (ITK takes the voxels equal to one value: 0 and 1 only)
    image = sitk.GetImageFromArray(mask)

    def count(foreground: int) -> int:
        runs = sitk.BinaryImageToLabelMapFilter()
        runs.SetFullyConnected(False)
        runs.SetInputForegroundValue(foreground)
        runs.SetOutputBackgroundValue(0)
        runs.Execute(image)
        return int(runs.GetNumberOfObjects())

    if not (foreground and background):
        return (count(1), 0) if foreground else (0, count(0) if background else 0)
    with Threads(worker_threads()) as threads:
        parts, background_parts = threads.call(lambda: count(1), lambda: count(0))
    return parts, background_parts


def border_has_zero(mask: np.ndarray) -> bool:
    """Whether a voxel on the grid's border (on any of its faces) is 0."""
    return any(not np.all(mask.take(end, axis=axis)) for axis in range(mask.ndim) for end in (0, -1))


def in_labels(labels: np.ndarray, chosen, count: int) -> np.ndarray:
    """``np.isin(labels, chosen)`` for labels ``0 .. count``, by one lookup in a table of ``count + 1``
    (NumPy's ``isin`` first takes the labels' minimum and maximum and an int64 copy of the grid less
    the minimum: on a CT's labels a third of the time is its own lookup).

    Examples
    --------
    >>> import numpy as np
    >>> in_labels(np.array([0, 3, 1, 3, 7]), [3, 7], 7).tolist()
    [False, True, False, True, True]
    """
    table = np.zeros(int(count) + 1, dtype=bool)
    table[np.asarray(list(chosen), dtype=np.int64)] = True
    return table[labels]


def fill_holes(mask: np.ndarray, *, in_place: bool = False) -> np.ndarray:
    """The mask with its enclosed cavities filled: the face-connected parts of the background that do
    not reach the grid's border (as ITK's ``BinaryFillhole`` with face connectivity, 2-4 x faster).

    ``in_place``: a ``bool`` mask is filled itself and returned (no boolean copy of the grid).

    A background of one part that reaches the border, the usual case, holds no hole: it is only
    counted (:func:`component_counts`, no label grid).
    """
    mask = np.asarray(mask)
    if mask.size == 0 or (component_counts(mask, foreground=False)[1] <= 1 and border_has_zero(mask)):
        return mask if in_place and mask.dtype == bool else mask != 0
    background, count = label_components(mask == 0)
    outside = np.zeros(count + 1, dtype=bool)
    for axis in range(3):
        for end in (0, -1):
            outside[background.take(end, axis=axis)] = True
    hole = ~outside
    hole[0] = False  # (label 0 is the mask itself)
    if in_place and mask.dtype == bool:
        if hole.any():
            mask |= hole[background]
        return mask
    if not hole.any():
        return mask != 0
    return (mask != 0) | hole[background]


def crop(array: np.ndarray, lower, upper, *, equal_to=None, nonzero: bool = False) -> np.ndarray:
    """``array[lower:upper]`` with zeros where the window leaves the array.

    ``equal_to``: the ``bool`` window ``array[lower:upper] == equal_to`` instead, False outside the
    array (one label of a label map, compared straight into the window: no grid-sized comparison
    and copy of it); ``nonzero``: the ``bool`` window ``array[lower:upper] != 0`` likewise.
    """
    lower, upper = np.asarray(lower), np.asarray(upper)
    shape = np.asarray(array.shape)
    source_lo, source_hi = np.maximum(lower, 0), np.minimum(upper, shape)
    as_bool = equal_to is not None or nonzero
    out = np.zeros(tuple(upper - lower), dtype=bool if as_bool else array.dtype)
    target_lo = source_lo - lower
    target_hi = target_lo + (source_hi - source_lo)
    target = out[target_lo[0] : target_hi[0], target_lo[1] : target_hi[1], target_lo[2] : target_hi[2]]
    source = array[source_lo[0] : source_hi[0], source_lo[1] : source_hi[1], source_lo[2] : source_hi[2]]
    if equal_to is not None:
        np.equal(source, equal_to, out=target)
    elif nonzero:
        np.not_equal(source, 0, out=target)
    else:
        target[...] = source
    return out


def nearest_voxel_within(
    point_lps, mask: np.ndarray, geometry: ImageGeometry, reach_mm: float
) -> tuple[np.ndarray, float] | None:
    """The mask voxel at ``point_lps`` (distance 0), else the nearest one within ``reach_mm``; None if none."""
    point = np.asarray(point_lps, dtype=float).reshape(3)
    voxel = np.rint(geometry.lps_to_zyx(point[None, :])[0]).astype(int)
    shape = np.asarray(mask.shape)
    if np.all((voxel >= 0) & (voxel < shape)) and mask[tuple(voxel)]:
        return voxel, 0.0
    reach = np.ceil(reach_mm / np.asarray(geometry.spacing_zyx)).astype(int) + 1
    lower, upper = np.clip(voxel - reach, 0, shape), np.clip(voxel + reach + 1, 0, shape)
    candidates = np.argwhere(mask[lower[0] : upper[0], lower[1] : upper[1], lower[2] : upper[2]]) + lower
    if candidates.size:
        distance = np.linalg.norm(geometry.zyx_to_lps(candidates) - point, axis=1)
        best = int(np.argmin(distance))
        if distance[best] <= reach_mm:
            return candidates[best], float(distance[best])
    return None


def polydata_points(polydata: vtk.vtkPolyData) -> np.ndarray:
    """Points of a polydata as an ``(N, 3)`` float array."""
    return numpy_support.vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)


def polydata_triangles(polydata: vtk.vtkPolyData) -> np.ndarray:
    """Triangles of an all-triangle polydata as an ``(M, 3)`` int array."""
    polys = polydata.GetPolys()
    if polys.GetNumberOfCells() == 0:
        return np.zeros((0, 3), dtype=np.int64)
    offsets = numpy_support.vtk_to_numpy(polys.GetOffsetsArray())
    if not np.all(np.diff(offsets) == 3):
        msg = "mesh must contain triangles only"
        raise ValueError(msg)
    return numpy_support.vtk_to_numpy(polys.GetConnectivityArray()).reshape(-1, 3).astype(np.int64)


def triangle_cells(triangles: np.ndarray) -> vtk.vtkCellArray:
    """``(N, 3)`` vertex indices as a VTK cell array of triangles (copied)."""
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    cells = vtk.vtkCellArray()
    offsets = numpy_support.numpy_to_vtkIdTypeArray(np.arange(0, triangles.size + 1, 3, dtype=np.int64), deep=True)
    cells.SetData(offsets, numpy_support.numpy_to_vtkIdTypeArray(triangles.ravel(), deep=True))
    return cells


def add_point_array(polydata: vtk.vtkPolyData, name: str, values, *, dtype=np.float32, field: bool = False):
    """Add (or replace) a named point array (or field-data array) and return it."""
    array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, dtype=dtype), deep=True)
    array.SetName(name)
    (polydata.GetFieldData() if field else polydata.GetPointData()).AddArray(array)
    return array


def _glibc_trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return None


_MALLOC_TRIM = _glibc_trim()


def return_free_memory() -> None:
    """Give the memory freed by worker threads back to the system (glibc's ``malloc_trim``; elsewhere nothing).

    glibc keeps each thread's freed blocks in that thread's arena: after the Laplace threads' row
    blocks are freed, they would stay resident through the later stages of a run.
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def worker_threads() -> int:
    """Threads the NumPy and SciPy work shares out: SimpleITK's global default, which batch workers cap,
    and at most the cores (their sparse products, gathers, sorts and ufuncs release the GIL)."""
    import SimpleITK as sitk  # (heavy: SimpleITK; arrays' importers need not load it)

    return max(1, min(os.cpu_count() or 1, sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()))


class Threads:
    """Runs ``function(k)`` for ``k = 0 .. count-1`` on a pool where there is more than one thread.

    The results come back in order, so a sum over them is the same on any pool: split work by a
    fixed rule (blocks of a fixed size, the axes), never by the thread count.

    Examples
    --------
    >>> with Threads(2) as threads:
    ...     threads.map(lambda k: k * k, 4), threads.call(lambda: "a", lambda: "b")
    ([0, 1, 4, 9], ['a', 'b'])
    """

    def __init__(self, threads: int = 1) -> None:
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="colontexture") if threads > 1 else None

    def map(self, function: Callable[[int], object], count: int) -> list:
        if self._pool is None or count < 2:
            return [function(k) for k in range(count)]
        return list(self._pool.map(function, range(count)))

    def call(self, *functions: Callable[[], object]) -> list:
        """``[f() for f in functions]``, side by side: independent tasks of different kinds."""
        return self.map(lambda k: functions[k](), len(functions))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

    def __enter__(self) -> Threads:
        return self

    def __exit__(self, *_) -> None:
        self.close()


FILL_CHUNK_ELEMENTS = 1 << 24  # elements filled at a time by a thread (64 MB of int32)
THREADED_FILL_ELEMENTS = 1 << 26  # from this size on, a new array is filled on the worker threads


def full(size: int, value, dtype) -> np.ndarray:
    """``np.full(size, value, dtype)``, a large array filled by the worker threads, a chunk each.

    The kernel hands a new array its pages as it is first written, and that is most of the time of
    filling a box-sized grid (the Laplace domain's codes): two threads fill it in well under half
    the time of one.

    Examples
    --------
    >>> full(5, -1, np.int32).tolist()
    [-1, -1, -1, -1, -1]
    """
    if size < THREADED_FILL_ELEMENTS:
        return np.full(size, value, dtype=dtype)
    out = np.empty(size, dtype=dtype)
    step = FILL_CHUNK_ELEMENTS
    with Threads(worker_threads()) as threads:
        threads.map(lambda k: out[k * step : (k + 1) * step].fill(value), -(-size // step))
    return out
