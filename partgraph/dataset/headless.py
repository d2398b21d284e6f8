"""Open3D for the build's worker processes, without its drawing package.

``import open3d`` imports ``open3d.visualization`` unconditionally, and that pulls in
dash, plotly and flask: about half a second and some 500 modules, in the forkserver
every worker forks from, before the first shape starts. Workers only use Open3D's
geometry (raycasting scenes), so this module, which the pool's forkserver preloads
instead of Open3D itself, puts an empty module in that package's place and then
imports Open3D. Nothing else imports it: in any other process ``open3d`` stays whole.
"""

from __future__ import annotations

import sys
import types

if "open3d" not in sys.modules:
    sys.modules.setdefault("open3d.visualization", types.ModuleType("open3d.visualization"))

import open3d  # noqa: E402,F401
