"""The lower layers load only what they use: the io layer without Open3D or torch, and the
package itself without its layers until a name is asked for."""

import subprocess
import sys


def _loaded_after(code):
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\n"
                          "print(' '.join(sorted(m for m in ('open3d', 'torch', 'numpy', "
                          "'o3dtrack.tracking.models') if m in sys.modules)))"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def test_the_io_layer_imports_without_open3d_or_torch():
    loaded = _loaded_after("import o3dtrack.io.recording, o3dtrack.io.sources, o3dtrack.io.output, "
                           "o3dtrack.io.matching, o3dtrack.io.uarm, o3dtrack.io.result")
    assert "open3d" not in loaded and "torch" not in loaded


def test_the_package_loads_its_layers_when_a_name_is_asked_for():
    assert _loaded_after("import o3dtrack") == set()
    loaded = _loaded_after("import o3dtrack\nassert o3dtrack.GraphModel.kind == 'graph'\n"
                           "assert 'GraphModel' in dir(o3dtrack)")
    assert "o3dtrack.tracking.models" in loaded and "torch" not in loaded
