"""Export stylized faces for other tools: glTF 2.0 (.glb / .gltf) rigs with ARKit morph targets.

- :func:`export_face` -- a stylized (or plain D_S) face: mesh, UVs, normals, 53 morph targets,
  an animation clip, the linearisation report (``docs/export.md``).
- :func:`write_gltf` / :func:`read_gltf` -- the writer and a reader of its own files.
- :mod:`mi_lego.export.validate` -- the Khronos glTF-Validator, when installed (``tools/gltf/``).
"""

from .face import DEMO_CLIP, export_face, format_report, report_path
from .gltf import GLTF_SUFFIXES, ExportError, MeshExport, check_output_path, read_gltf, to_glb, write_gltf

__all__ = ["DEMO_CLIP", "export_face", "format_report", "report_path", "GLTF_SUFFIXES", "ExportError", "MeshExport",
           "check_output_path", "read_gltf", "to_glb", "write_gltf"]
