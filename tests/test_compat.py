"""The deprecated module paths of the redesign (issue 21): each warns once on import and re-exports
the new module's objects (the same objects, not copies)."""

import importlib
import sys
import warnings

import pytest

from mi_lego._compat import MOVED, SUBMODULES

#: (old path, a name it re-exports, where that object lives now)
CASES = [
    ("mi_lego.encode", "MAGE", "mi_lego.mage.model"),
    ("mi_lego.encoders", "get_encoder", "mi_lego.image_encoders.base"),
    ("mi_lego.styles", "sculpt_recipe", "mi_lego.lego.exemplars"),
    ("mi_lego.stylize", "stylize_target", "mi_lego.lego.stylize"),
    ("mi_lego.stylize", "run_lego_demo", "mi_lego.lego.demo"),
    ("mi_lego.stylize", "fit_coefficients", "mi_lego.lego.fit"),
    ("mi_lego.fit", "fit_target", "mi_lego.lego.fit"),
    ("mi_lego.losses", "TransferLoss", "mi_lego.lego.losses"),
    ("mi_lego.demo", "run_demo", "mi_lego.lego.demo"),
    ("mi_lego.train.finetune", "finetune", "mi_lego.lego.finetune"),
]


def _fresh_import(name):
    for k in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
        del sys.modules[k]
    return importlib.import_module(name)


def test_every_old_path_is_covered():
    assert {c[0] for c in CASES} == set(MOVED)


@pytest.mark.parametrize("old,attr,home", CASES)
def test_old_path_warns_and_reexports(old, attr, home):
    with pytest.warns(DeprecationWarning, match=old.replace(".", r"\.") + " is deprecated"):
        mod = _fresh_import(old)
    assert getattr(mod, attr) is getattr(importlib.import_module(home), attr)
    assert attr in dir(mod)
    with pytest.raises(AttributeError, match="moved to"):
        getattr(mod, "no_such_name")


def test_old_submodules_are_the_new_modules():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        for old, new in SUBMODULES.items():
            _fresh_import(old.rpartition(".")[0])
            assert importlib.import_module(old) is importlib.import_module(new), old


def test_old_fit_functions_keep_their_signatures():
    import numpy as np

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        old = _fresh_import("mi_lego.fit")
    from mi_lego.mesh.registration import umeyama

    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R, t, s = old.umeyama(src, 2 * src + 1)
    assert s == pytest.approx(2.0) and np.allclose(R, np.eye(3)) and np.allclose(t, 1.0)
    assert isinstance(old.umeyama(src, src), tuple) and umeyama(src, src).scale == pytest.approx(1.0)
    n = old.pca_normals(src[:3], src)
    assert n.shape == (3, 3) and np.allclose(np.linalg.norm(n, axis=1), 1)
