"""Hostile input (issue 17): each case gets one clear error line, exit 2, and nothing written."""

from __future__ import annotations

import gzip
import os

import pytest
import SimpleITK as sitk

from ColonTextureLib.batch import Case, case_request, read_cases
from ColonTextureLib.cli import main
from ColonTextureLib.errors import InputError
from ColonTextureLib.synthetic import phantoms


@pytest.fixture(scope="module")
def tube_image():
    tube = phantoms.tube_phantom(spacing=(1.5, 1.5, 1.5))
    return tube.geometry.to_sitk(tube.mask)


def _refused(capsys, args, fragment: str, out) -> None:
    assert main([*args, "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], lines
    assert not out.exists()


@pytest.mark.parametrize("name", ["colon.nii", "colon.nii.gz"])
def test_a_truncated_nifti_is_refused(tube_image, tmp_path, capsys, name):
    whole = tmp_path / name
    sitk.WriteImage(tube_image, str(whole))
    data = gzip.decompress(whole.read_bytes()) if name.endswith(".gz") else whole.read_bytes()
    cut = tmp_path / ("cut_" + name)
    half = data[: len(data) // 2]
    cut.write_bytes(gzip.compress(half) if name.endswith(".gz") else half)
    _refused(capsys, ["run", str(cut), "--mask"], "truncated", tmp_path / "out")
    # a .gz stream cut short (not recompressed) is refused too
    if name.endswith(".gz"):
        raw = whole.read_bytes()
        (tmp_path / "short.nii.gz").write_bytes(raw[: len(raw) // 2])
        _refused(capsys, ["run", str(tmp_path / "short.nii.gz"), "--mask"], "truncated", tmp_path / "out2")


@pytest.mark.parametrize(("spacing", "fragment"), [(0.0015, "metres"), (1e-5, "metres"), (1000.0, "implausible")])
def test_implausible_spacing_is_refused(tube_image, tmp_path, capsys, spacing, fragment):
    image = sitk.Image(tube_image)
    image.SetSpacing((spacing,) * 3)
    path = tmp_path / "odd.nrrd"
    sitk.WriteImage(image, str(path))
    _refused(capsys, ["run", str(path), "--mask"], fragment, tmp_path / "out")


def test_a_pipe_is_refused_without_hanging(tmp_path, capsys):
    fifo = tmp_path / "pipe.nrrd"
    os.mkfifo(fifo)
    _refused(capsys, ["run", str(fifo), "--mask"], "not a regular file", tmp_path / "out")


def test_a_non_orthonormal_direction_is_refused(tube_image, tmp_path, capsys):
    path = tmp_path / "sheared.nrrd"
    sitk.WriteImage(tube_image, str(path))
    text = path.read_bytes()
    header, _, body = text.partition(b"\n\n")
    lines = [
        b"space directions: (1.5,0,0) (1.5,1.5,0) (0,0,1.5)" if line.startswith(b"space directions") else line
        for line in header.split(b"\n")
    ]
    path.write_bytes(b"\n".join(lines) + b"\n\n" + body)
    _refused(capsys, ["run", str(path), "--mask"], "geometry", tmp_path / "out")


def test_manifests_are_read_strictly(tmp_path):
    mask = tmp_path / "m.nrrd"
    mask.write_bytes(b"")
    bom = tmp_path / "bom.csv"
    bom.write_bytes("\ufeffid,input\na,m.nrrd\n".encode())
    assert [c.id for c in read_cases(bom)] == ["a"]  # Excel's byte-order mark
    latin = tmp_path / "latin.csv"
    latin.write_bytes("id,input\nd\xe9j\xe0,m.nrrd\n".encode("latin-1"))
    with pytest.raises(InputError, match="not UTF-8"):
        read_cases(latin)
    extra = tmp_path / "extra.csv"
    extra.write_text("id,input,mode,closed\na,m.nrrd,mask,true\n")
    with pytest.raises(InputError, match="unknown column"):
        read_cases(extra)
    base = {"id": "a", "input": str(mask), "mode": "mask"}
    assert case_request(Case(**base, parameters={"closed": "false"})).closed is False
    assert case_request(Case(**base, parameters={"closed": "Yes"})).closed is True
    with pytest.raises(InputError, match="closed must be true or false"):
        case_request(Case(**base, parameters={"closed": "maybe"}))


def _dicom_series(folder, slices: int = 8):
    """A small synthetic DICOM series (24 x 24 x ``slices``, 1.5 mm), one file per slice."""
    import numpy as np

    folder.mkdir()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    rng = np.random.default_rng(0)
    for k in range(slices):
        image = sitk.GetImageFromArray(rng.integers(-1000, 100, (24, 24)).astype(np.int16))
        image.SetSpacing((1.5, 1.5))
        tags = {
            "0008|0060": "CT", "0020|000d": "1.2.3", "0020|000e": "1.2.3.4", "0020|0032": f"0\\0\\{1.5 * k}",
            "0020|0037": "1\\0\\0\\0\\1\\0", "0020|0013": str(k + 1), "0008|0018": f"1.2.3.4.{k + 1}",
        }  # fmt: skip
        for tag, value in tags.items():
            image.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(image)
    return sorted(folder.iterdir())


@pytest.mark.parametrize("which", ["last", "middle"])
def test_a_dicom_series_with_a_corrupt_slice_is_refused_by_name(tmp_path, capsys, which):
    from ColonTextureLib.io import read_image

    files = _dicom_series(tmp_path / "series")
    (tmp_path / "series" / "README.txt").write_text("notes beside the series are ignored")
    assert read_image(tmp_path / "series").GetSize() == (24, 24, 8)
    broken = files[-1] if which == "last" else files[len(files) // 2]
    data = broken.read_bytes()
    broken.write_bytes(data[: len(data) - 100])  # a slice cut short: GDCM leaves it out of the series
    _refused(capsys, ["run", str(tmp_path / "series")], broken.name, tmp_path / "out")
