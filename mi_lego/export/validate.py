"""The Khronos glTF-Validator (npm ``gltf-validator``), run with node from ``tools/gltf/validate.mjs``.

Install once: ``npm ci --omit=dev --prefix tools/gltf`` (``scripts/install_web_tools.sh`` does it,
with Chromium for the viewer test); ``node_modules`` there is git-ignored.
``python -m mi_lego.export.validate FILE...`` prints the issue counts and every issue.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

from ..errors import MiLegoError
from ..resources import tools_dir

TOOLS = tools_dir("gltf")
SCRIPT = TOOLS / "validate.mjs"
INSTALL_HINT = "install it with `npm ci --omit=dev --prefix tools/gltf` (or scripts/install_web_tools.sh)"


class ValidatorMissing(MiLegoError):
    """node or the gltf-validator package is not installed."""


def validator_available() -> str | None:
    """None when the validator can run, else why not."""
    if shutil.which("node") is None:
        return "node is not installed"
    if not SCRIPT.is_file():
        return f"{SCRIPT} is missing (a source checkout is needed)"
    if not (TOOLS / "node_modules" / "gltf-validator").is_dir():
        return f"the npm package gltf-validator is not installed in {TOOLS}; {INSTALL_HINT}"
    return None


def validate(*paths: str | os.PathLike, timeout: float = 300) -> list[dict]:
    """One report per file: ``{"file", "issues": {"numErrors", "numWarnings", "numInfos",
    "numHints", "messages": [...]}, "info": {...}}``. Raises :class:`ValidatorMissing`."""
    why = validator_available()
    if why:
        raise ValidatorMissing(f"glTF-Validator unavailable: {why}")
    r = subprocess.run(["node", str(SCRIPT), *map(str, paths)], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise MiLegoError(f"glTF-Validator failed (exit {r.returncode}): {r.stderr.strip()[-400:]}")
    return json.loads(r.stdout)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        reports = validate(*argv)
    except MiLegoError as e:
        print(f"validate: error: {e}", file=sys.stderr)
        return 2
    bad = 0
    for rep in reports:
        i = rep["issues"]
        print(f"{rep['file']}: {i['numErrors']} errors, {i['numWarnings']} warnings, {i['numInfos']} infos, "
              f"{i['numHints']} hints")
        for m in i["messages"]:
            print(f"  [{m['severity']}] {m['code']} {m.get('pointer', '')}: {m['message']}")
        bad += i["numErrors"] + i["numWarnings"]
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
