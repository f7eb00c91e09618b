"""Where the ICT-FaceKit data lives, and how a user gets it.

Lookup order for the data folder (first hit wins):

1. the ``MI_LEGO_DATA`` environment variable,
2. ``data_dir`` in ``./mi-lego.toml`` or ``~/.config/mi-lego/config.toml``,
3. the user cache ``$XDG_CACHE_HOME/mi-lego/ict_facekit`` (``~/.cache/...``),
   filled by :func:`fetch` (``mi-lego data fetch``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import tomllib
import urllib.request
import zipfile
from pathlib import Path

from ..errors import MiLegoError

#: The upstream repository and the commit our converter was checked against.
UPSTREAM_REPO = "ICT-VGL/ICT-FaceKit"
UPSTREAM_COMMIT = "da5f95a607f5e6b37755b38d3385d7f2853732e5"
UPSTREAM_ZIP = f"https://codeload.github.com/{UPSTREAM_REPO}/zip/{UPSTREAM_COMMIT}"

MODEL_FILES = {
    "full": "ict_face_model_full_f32.npz",
    "head": "ict_face_model_head11248_f32.npz",
    "narrow": "ict_face_model_narrow6706_f16.npz",
}


#: The checksum list shipped with the data folder (``sha256sum`` format).
SUMS_FILE = "SHA256SUMS.txt"
REFETCH = "re-run `mi-lego data fetch` / `mi-lego data convert`, or copy the data folder again"


class DataNotFoundError(MiLegoError, FileNotFoundError):
    """The ICT-FaceKit data folder is missing, incomplete or damaged."""


def read_sums(folder: Path) -> dict[str, str]:
    """``{file name: sha256 hex}`` of the folder's SHA256SUMS.txt ({} when it has none)."""
    p = Path(folder) / SUMS_FILE
    if not p.is_file():
        return {}
    out = {}
    for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        digest, _, name = line.strip().partition("  ")
        if len(digest) != 64 or not name:
            raise DataNotFoundError(f"{p}, line {i}: not a sha256sum line ('<64 hex digits>  <file>')")
        out[name.lstrip("*")] = digest.lower()
    return out


_HASHED: dict[tuple, str] = {}


def sha256(path: Path) -> str:
    """sha256 of a file, computed once per (path, size, mtime) in a process."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _HASHED:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _HASHED[key] = h.hexdigest()
    return _HASHED[key]


def verify(folder: Path, names=None) -> dict[str, str]:
    """``{file: "ok" | "missing" | "differs"}`` for the files (default: all) listed in SHA256SUMS.txt."""
    sums = read_sums(folder)
    out = {}
    for name in (sums if names is None else [n for n in names if n in sums]):
        p = Path(folder) / name
        out[name] = "missing" if not p.is_file() else ("ok" if sha256(p) == sums[name] else "differs")
    return out


def check_file(path: Path) -> None:
    """Raise :class:`DataNotFoundError` naming ``path`` when SHA256SUMS.txt lists it with another digest."""
    if verify(path.parent, [path.name]).get(path.name) == "differs":
        raise DataNotFoundError(f"{path}: does not match its {SUMS_FILE} entry (truncated or modified); {REFETCH}")


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mi-lego" / "ict_facekit"


def _config_data_dir() -> Path | None:
    for cfg in (Path("mi-lego.toml"), Path(os.path.expanduser("~/.config/mi-lego/config.toml"))):
        if cfg.is_file():
            try:
                entry = tomllib.loads(cfg.read_text()).get("data_dir")
            except tomllib.TOMLDecodeError as e:
                raise DataNotFoundError(f"{cfg}: not valid TOML ({e})") from None
            if entry:
                p = Path(os.path.expanduser(entry))
                return p if p.is_absolute() else (cfg.parent / p).resolve()
    return None


def data_dir(explicit: str | os.PathLike | None = None, check: bool = True) -> Path:
    """The ICT-FaceKit data folder (see the module docstring for the lookup order).

    Raises :class:`DataNotFoundError` with what to do when no folder holds the model.
    """
    if explicit is not None:
        candidates = [("argument", Path(explicit))]
    else:
        candidates = []
        if os.environ.get("MI_LEGO_DATA"):
            candidates.append(("MI_LEGO_DATA", Path(os.environ["MI_LEGO_DATA"]).expanduser().absolute()))
        cfg = _config_data_dir()
        if cfg is not None:
            candidates.append(("config data_dir", cfg))
        candidates.append(("user cache", cache_dir()))
    source, path = candidates[0]
    if not check:
        return path
    if not path.is_dir() or not any((path / f).is_file() for f in MODEL_FILES.values()):
        raise DataNotFoundError(
            f"ICT-FaceKit data not found at {path} (from {source}). "
            "Point MI_LEGO_DATA at a folder holding ict_face_model_*.npz "
            "(e.g. export MI_LEGO_DATA=../shared/ict_facekit), or run "
            "`mi-lego data fetch` (needs internet) to download and convert ICT-FaceKit, "
            "or `mi-lego data convert FACEXMODEL_DIR OUT_DIR` on a local copy of its FaceXModel/ folder.")
    return path


def find_model_file(region: str, folder: Path) -> tuple[Path, bool]:
    """The npz file to load ``region`` from: ``(path, needs_slicing)``.

    The region's own file is preferred; otherwise the full file is sliced.
    """
    own = folder / MODEL_FILES[region]
    if own.is_file():
        return own, False
    full = folder / MODEL_FILES["full"]
    if full.is_file():
        return full, region != "full"
    raise DataNotFoundError(f"{folder} holds neither {own.name} nor {full.name}; "
                            "re-run `mi-lego data convert` or `mi-lego data fetch`.")


def fetch(dest: str | os.PathLike | None = None, url: str = UPSTREAM_ZIP,
          source_dir: str | os.PathLike | None = None) -> Path:
    """Download ICT-FaceKit's ``FaceXModel/`` and convert it into ``dest`` (default: the cache).

    ``source_dir`` skips the download and converts a local FaceXModel folder (or an
    unpacked repository holding one) instead: the same code path without network.
    Returns the folder that now holds the converted model.
    """
    from .convert import convert_facexmodel

    dest = Path(dest) if dest is not None else cache_dir()
    with tempfile.TemporaryDirectory(prefix="mi-lego-fetch-") as tmp:
        if source_dir is None:
            zpath = Path(tmp) / "ict.zip"
            try:
                with urllib.request.urlopen(url, timeout=60) as r, open(zpath, "wb") as f:
                    shutil.copyfileobj(r, f)
            except OSError as e:
                raise DataNotFoundError(
                    f"could not download {url} ({e}). On a machine without internet, copy "
                    "ICT-FaceKit's FaceXModel/ folder here and run "
                    "`mi-lego data convert FACEXMODEL_DIR OUT_DIR`, then set MI_LEGO_DATA=OUT_DIR.") from None
            with zipfile.ZipFile(zpath) as z:
                z.extractall(tmp)
            root = Path(tmp)
        else:
            root = Path(source_dir)
        hits = [root] if (root / "generic_neutral_mesh.obj").is_file() else sorted(
            p.parent for p in root.rglob("FaceXModel/generic_neutral_mesh.obj"))
        if not hits:
            raise DataNotFoundError(f"no FaceXModel/generic_neutral_mesh.obj under {root}")
        convert_facexmodel(hits[0], dest)
    return dest
