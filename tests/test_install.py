"""An install that works from any folder (issue 17, item 3): build the wheel, install it (not
editable) into a fresh venv, and run the main commands from an empty folder."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# about 40 s on the idle 2-core machine (wheel, venv, demo, a one-iteration fine-tune, renders):
# under the ~60 s line for `slow`, so it runs with every test run


def _run(cmd, cwd, env, timeout=900):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(venv python, its site-packages)`` with the wheel installed (no dependencies: those come
    from this interpreter's site-packages through a .pth file, so torch is not installed again)."""
    import torch

    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"  # only what the wheel is built from: no runs/, results/, tests/ or generated meshes
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.obj", "*.json", ".gitignore", "*.tmp*")
    for name in ("mi_lego", "scenes", "styles", "configs"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore if name == "styles" else shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", tmp / "wheel", src], tmp, env)
    (wheel,) = (tmp / "wheel").glob("mi_lego-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp, env)
    py = venv / "bin" / "python"
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp, env).strip())
    (site / "_mi_lego_test_deps.pth").write_text(str(Path(torch.__file__).resolve().parents[1]) + "\n")
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", wheel], tmp, env)
    return py, site


def test_installed_wheel_runs_from_an_empty_folder(installed, tmp_path):
    py, site = installed
    cli = py.parent / "mi-lego"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env.update(MI_LEGO_CACHE=str(tmp_path / "cache"), MI_LEGO_OPS_CACHE=str(tmp_path / "ops"),
               XDG_CACHE_HOME=str(tmp_path / "xdg"), MI_LEGO_DATA=os.environ["MI_LEGO_DATA"])
    work = tmp_path / "empty"
    work.mkdir()
    where = _run([py, "-c", "import mi_lego, mi_lego.resources as r; print(mi_lego.__file__); print(r.scene('eval'));"
                  " print(r.config('finetune')); print(r.is_installed_copy())"], work, env).split()
    assert all(Path(p).is_relative_to(site) for p in where[:3]) and where[3] == "True", where  # the wheel's copy
    assert "mi-lego 0.1.0" in _run([cli, "--version"], work, env)

    _run([cli, "demo", "--out", "demo", "--res", "32", "--spp", "1", "--frames", "2"], work, env)
    assert (work / "demo" / "lego" / "overview.png").is_file() and (work / "demo" / "identity00_neutral.obj").is_file()

    out = _run([cli, "finetune", "--style", "caricature", "--out", "x", "--iterations", "1", "--res", "16",
                "--set", "sheet_res=32", "--no-progress"], work, env)
    assert (work / "x" / "D_T.pt").is_file() and "1 iterations" in out
    assert (tmp_path / "cache" / "styles" / "caricature" / "M_T.obj").is_file()  # the exemplar went to the cache
    assert not list(site.rglob("M_S.obj")) and not list(site.rglob("*.tmp*"))  # the package stays as installed

    _run([cli, "stylize", "demo/identity00_neutral.obj", "--style", "x", "--out", "s.obj"], work, env)
    _run([cli, "render", "s.obj", "--out", "r", "--res", "16", "--spp", "1"], work, env)  # the default rig: package data
    assert len(list((work / "r").glob("*.exr"))) == 10 and (work / "r" / "contact_sheet.png").is_file()
    assert sorted(p.name for p in work.iterdir()) == ["demo", "r", "s.obj", "x"]
