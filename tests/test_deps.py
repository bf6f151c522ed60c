"""A scan without its packages (an extension zip built --no-torch, a bare Python) says what to
install in one line instead of an ImportError traceback."""
import subprocess
import sys

import pytest

from auto3r.core import deps

CODE = """import sys
sys.modules["torch"] = None
from auto3r.auto3r_addon.cli import main
main(["scan", "--out", sys.argv[1]])
"""


def test_missing_package_is_named_with_the_install_line(monkeypatch):
    deps.require_scan_dependencies()  # this environment has them all
    monkeypatch.setitem(deps.SCAN_PACKAGES, "auto3r_no_such_module", "no-such-dist")
    with pytest.raises(deps.MissingDependency) as e:
        deps.require_scan_dependencies()
    msg = str(e.value)
    assert "\n" not in msg and "lacks no-such-dist" in msg and "-m pip install no-such-dist" in msg


def test_cli_without_torch_exits_with_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-c", CODE, str(tmp_path / "scan")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("auto3r: error: ") and "lacks torch" in lines[0]
    assert "download.pytorch.org/whl/cpu" in lines[0]
    assert not (tmp_path / "scan").exists()  # nothing created
