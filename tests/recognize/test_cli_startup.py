"""`cellctl recognize` start-up: the CLI parses one command (the other commands' modules, e.g. the
config schema, are not imported) and Open3D's plotly viewer is loaded only when called."""
import subprocess
import sys

import numpy as np

CHILD = r"""
import sys
from cellctl import cli
cli._defer_open3d_plotly()
p = cli.build_parser(only="recognize")
a = p.parse_args(["recognize", "--model", "m.ply", "--scene", "s.ply", "--json"])
assert a._module == "recognize" and a.json
import cellctl.vision.recognize, cellctl.vision.io, open3d
loaded = sorted(m for m in ("cellctl.config", "dash", "plotly", "scipy.ndimage") if m in sys.modules)
assert not loaded, loaded
# the viewer still works, and stays bound as Open3D binds it
pc = open3d.geometry.PointCloud(open3d.utility.Vector3dVector([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]))
fig = open3d.visualization.get_plotly_fig([pc])
assert type(fig).__name__ == "Figure", type(fig)
assert callable(open3d.visualization.draw_plotly) and "dash" in sys.modules
print("ok")
"""


def test_recognize_start_imports_only_what_it_uses():
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_cli_parses_the_named_command_with_the_whole_list():
    from cellctl import cli

    assert cli._command_of(["-v", "recognize", "--json"]) == "recognize"
    assert cli._command_of(["-vv", "locate"]) == "locate"
    assert cli._command_of(["-h"]) is None and cli._command_of([]) is None
    assert cli._command_of(["bogus", "recognize"]) is None
    # every command stays listed (help, "invalid choice") when one is parsed
    p = cli.build_parser(only="measure")
    choices = next(a for a in p._actions if a.dest == "command").choices
    assert sorted(choices) == sorted(cli.COMMANDS)


def test_min3_filters_equal_scipy():
    from scipy.ndimage import maximum_filter, minimum_filter

    from cellctl.vision.recognize import _min3

    rng = np.random.default_rng(7)
    for shape in ((1, 1), (1, 7), (5, 1), (23, 17)):
        img = rng.uniform(0.2, 3.0, shape)
        img[rng.random(shape) < 0.3] = np.inf
        assert np.array_equal(_min3(img), minimum_filter(img, size=3, mode="constant", cval=np.inf))
        near = np.where(np.isfinite(img), img, -np.inf)
        assert np.array_equal(-_min3(-near), maximum_filter(near, size=3, mode="constant", cval=-np.inf))
