"""The one rule for every command that writes (:mod:`ColonTextureLib.targets`), on real files:
symbolic and hard links, files that exist and that do not, side files written by the tool or not."""

from __future__ import annotations

import os

import pytest

from ColonTextureLib.errors import InputError
from ColonTextureLib.targets import Output, check_outputs, same_file


def test_same_file_sees_through_links(tmp_path):
    original = tmp_path / "ct.nrrd"
    original.write_bytes(b"ct")
    os.link(original, tmp_path / "hard.nrrd")
    (tmp_path / "soft.nrrd").symlink_to(original)
    (tmp_path / "folder").symlink_to(tmp_path, target_is_directory=True)
    assert same_file(tmp_path / "hard.nrrd", original) and same_file(tmp_path / "soft.nrrd", original)
    assert same_file(tmp_path / "folder" / "new.png", tmp_path / "new.png")  # (neither exists)
    assert not same_file(tmp_path / "other.nrrd", original)


def test_an_output_that_is_an_input_or_another_output_is_refused(tmp_path):
    ct = tmp_path / "ct.nrrd"
    ct.write_bytes(b"ct")
    (tmp_path / "alias.nrrd").symlink_to(ct)
    with pytest.raises(InputError, match=r"--nrrd '.*alias.nrrd' is the CT '.*ct.nrrd'; writing would destroy it"):
        check_outputs([Output(tmp_path / "alias.nrrd", "--nrrd")], {"the CT": ct})
    with pytest.raises(InputError, match="--glb and --obj name the same file"):
        check_outputs([Output(tmp_path / "x.obj", "--glb"), Output(tmp_path / "x.obj", "--obj")], {})
    assert ct.read_bytes() == b"ct"
    check_outputs([Output(tmp_path / "x.glb", "--glb"), Output(tmp_path / "x.obj", "--obj")], {"the CT": ct})
