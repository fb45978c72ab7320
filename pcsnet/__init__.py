"""pcsnet: PCS-Net point-cloud simplification for surface reconstruction.

>>> import pcsnet
>>> cloud = pcsnet.read("examples/torus_scan.ply")
>>> result = pcsnet.simplify(cloud, ratio=0.1, mesh=True)
>>> pcsnet.write("out/points.ply", result, mesh="out/mesh.ply")
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from pcsnet.api import read, simplify, write
from pcsnet.pipeline import Result, SimplifyParams
from pcsnet.simplifier import Simplifier

try:
    __version__ = version("pcsnet")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["Result", "Simplifier", "SimplifyParams", "__version__", "read", "simplify", "write"]
