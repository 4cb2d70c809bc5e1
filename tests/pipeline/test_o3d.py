"""Open3D loaded without its visualisation, which still comes when asked for."""

import json
import subprocess
import sys


def _run(code: str) -> dict[str, object]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_open3d_works_without_importing_its_web_viewer() -> None:
    got = _run(
        "import json, sys\n"
        "import numpy as np\n"
        "from pipeline.cloud import PointCloud\n"
        "from pipeline.frontend.normals import estimate_normals\n"
        "xyz = np.random.default_rng(0).uniform(-1, 1, (500, 3))\n"
        "n = estimate_normals(PointCloud(xyz)).normals\n"
        "print(json.dumps({'normals': len(n), 'open3d': 'open3d' in sys.modules,\n"
        "                  'dash': 'dash' in sys.modules, 'plotly': 'plotly' in sys.modules}))"
    )
    assert got == {"normals": 500, "open3d": True, "dash": False, "plotly": False}


def test_the_visualisation_is_imported_on_first_use() -> None:
    got = _run(
        "import json, sys\n"
        "from pipeline.o3d import open3d\n"
        "o3d = open3d()\n"
        "before = 'dash' in sys.modules\n"
        "fn = o3d.visualization.draw_plotly\n"
        "import open3d.visualization as vis\n"
        "print(json.dumps({'before': before, 'after': 'dash' in sys.modules,\n"
        "                  'same': vis.draw_plotly is fn, 'again': open3d() is o3d}))"
    )
    assert got == {"before": False, "after": True, "same": True, "again": True}
