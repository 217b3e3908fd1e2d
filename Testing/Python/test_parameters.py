"""Each parameter's default, unit and range come from one place, and every check is derived from it."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ColonTextureLib.errors import InputError
from ColonTextureLib.parameters import Interval, Parameters, SegmentationParameters, default, gui_range, spec

ALL = [f for kind in (Parameters, SegmentationParameters) for f in dataclasses.fields(kind)]


def test_the_defaults_are_valid_and_inside_their_bounds():
    Parameters()
    SegmentationParameters()
    for field in ALL:
        bounds = field.metadata.get("bounds")
        if bounds is not None:
            assert field.default in bounds, field.name
        if field.metadata.get("choices"):
            assert field.default in field.metadata["choices"], field.name


def test_a_slider_offers_only_values_the_library_accepts():
    for field in ALL:
        gui, bounds = field.metadata.get("gui"), field.metadata.get("bounds")
        if gui is None:
            continue
        low, high = gui
        assert low < high and low <= field.default <= high, field.name
        if bounds is not None:
            assert low in bounds and high in bounds, (field.name, gui, str(bounds))
    assert gui_range("decimation") == (0.0, 0.95)
    assert gui_range("speed_power") == (0.0, 10.0)  # no gui range of its own: its bounds


@pytest.mark.parametrize("field", [f for f in ALL if f.metadata.get("bounds") is not None], ids=lambda f: f.name)
def test_a_value_past_either_end_is_one_clear_line(field):
    bounds: Interval = field.metadata["bounds"]
    kind = Parameters if field in dataclasses.fields(Parameters) else SegmentationParameters
    span = bounds.high - bounds.low
    for outside in (bounds.low - 0.5 * span - 1, bounds.high + 0.5 * span + 1, math.nan):
        with pytest.raises(InputError, match=rf"^{field.name} must be in [\[(]") as error:
            kind(**{field.name: outside})
        assert "\n" not in str(error.value)
    if bounds.low_open:
        with pytest.raises(InputError, match=field.name):
            kind(**{field.name: bounds.low})
    if bounds.high_open:
        with pytest.raises(InputError, match=field.name):
            kind(**{field.name: bounds.high})


def test_interval_ends():
    half_open = Interval(0, 1, high_open=True)
    assert 0 in half_open and 0.999 in half_open and 1 not in half_open and str(half_open) == "[0, 1)"
    assert str(Interval(1, 1000, low_open=True)) == "(1, 1000]"


def test_lookups_cover_both_parameter_sets():
    assert default("decimation") == Parameters().decimation
    assert default("fluid_threshold_hu") == SegmentationParameters().fluid_threshold_hu
    assert spec("air_threshold_hu").metadata["unit"] == "HU"
    with pytest.raises(KeyError, match="unknown parameter"):
        spec("nope")


def test_the_parameters_page_shows_the_table_written_from_the_fields():
    from conftest import REPO

    from ColonTextureLib.parameters import markdown_table

    page = (REPO / "docs" / "user" / "parameters.md").read_text()
    assert markdown_table() in page, (
        "docs/user/parameters.md's table is not the one ColonTextureLib.parameters.markdown_table() writes: "
        "paste its output there"
    )
