"""The error type the command line turns into one line and exit status 2."""
from __future__ import annotations

from pathlib import Path

import pytest

from em3d_core.errors import InputError, OutputExistsError


@pytest.mark.parametrize("path, field, expected", [
    (None, None, "bad value"),
    ("cam.toml", None, "cam.toml: bad value"),
    (None, "sensor.roi", "sensor.roi: bad value"),
    (Path("dir") / "cam.toml", "sensor.roi", f"{Path('dir') / 'cam.toml'}: sensor.roi: bad value"),
])
def test_message_names_the_file_then_the_field(path, field, expected):
    err = InputError("bad value", path=path, field=field)
    assert str(err) == expected and "\n" not in str(err)
    assert err.detail == "bad value" and err.field == field
    assert err.path == (None if path is None else str(path))


def test_is_a_value_error_and_output_exists_is_an_input_error():
    """Library callers may catch ValueError; the CLI catches InputError (exit 2) for both kinds."""
    with pytest.raises(ValueError):
        raise InputError("x")
    err = OutputExistsError("depth.exr exists; pass --force", path="out")
    assert isinstance(err, InputError) and str(err) == "out: depth.exr exists; pass --force"
