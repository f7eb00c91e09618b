"""mi_lego.io: atomic writes and the machine facts recorded next to every result."""

import json
import sys
from pathlib import Path

import pytest

from mi_lego.io import atomic_write_text, machine_info, package_versions


def test_atomic_write_replaces_whole_file_and_leaves_no_temp(tmp_path):
    p = tmp_path / "r.json"
    atomic_write_text(p, json.dumps({"a": 1}))
    atomic_write_text(p, json.dumps({"a": 2}))
    assert json.loads(p.read_text()) == {"a": 2}
    assert [q.name for q in tmp_path.iterdir()] == ["r.json"]


def test_machine_info_records_cpu_and_simd_level():
    info = machine_info()
    assert info["cpu_count"] >= 1 and info["python"] == sys.version.split()[0]
    if not Path("/proc/cpuinfo").exists():
        pytest.skip("no /proc/cpuinfo")
    flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    assert info["simd"] in flags.split() or info["simd"] == "none"
    # the widest one is reported: an AVX-512 host is not recorded as AVX2
    if "avx512f" in flags.split():
        assert info["simd"] == "avx512f"
    assert info["cpu_model"]
    json.dumps(info)


def test_package_versions_reports_missing_packages_without_importing():
    v = package_versions(("numpy", "no_such_package_xyz"))
    assert v["no_such_package_xyz"] == "missing" and v["numpy"][0].isdigit()
