"""`mi-lego stylize RECON_DIR`: a folder that is not a reconstruction is refused in one line."""

from __future__ import annotations

import pytest

from mi_lego.reconstruct import ReconstructError
from mi_lego.reconstruct.stylize_photo import is_reconstruction, stylize_photo


def test_not_a_reconstruction(tmp_path):
    assert not is_reconstruction(tmp_path)
    (tmp_path / "reconstruction.json").write_text("{not json")
    assert is_reconstruction(tmp_path)
    with pytest.raises(ReconstructError, match="not a mi-lego reconstruction"):
        stylize_photo(tmp_path, style=None, out=tmp_path / "o")
    assert not (tmp_path / "o").exists()
