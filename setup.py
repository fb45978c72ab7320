"""Build of the optional native extensions: ``pcsnet._co3ne`` (Co3Ne over geogram) and
``pcsnet._fits`` (the projection's local fits, the grid neighbour search, the elimination's
rounds, the relaxation's steps and the normals' orientation, plain C).

The metadata lives in pyproject.toml; this file only adds the extensions. ``_co3ne`` links
the static ``libgeogram.a`` and the TBB/OpenMP runtimes bundled in the ``geogram`` wheel,
found in the build environment (or under ``$GEOGRAM_PREFIX``; ``PCSNET_NO_CO3NE=1`` skips
it). When they cannot be found, or a compile fails, the package still installs without that
extension: ``pcsnet.mesh`` falls back to ball pivoting, ``pcsnet.project`` to NumPy
(``PCSNET_NO_FITS=1`` skips ``_fits``). Both are built for the generic target of the
compiler (no ``-march``), so a build runs on any CPU of its architecture.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import sysconfig
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

EXT_NAME = "pcsnet._co3ne"
SOURCE = "pcsnet/_co3ne/co3ne_module.cpp"


FITS_NAME = "pcsnet._fits"
FITS_SOURCE = "pcsnet/_fits/fits_module.c"


def _warn(message: str, name: str = EXT_NAME) -> None:
    print(f"WARNING: {name} not built: {message}", file=sys.stderr)


def _candidate_roots() -> list[Path]:
    """Directories that may hold geogram's include/ and lib64/ (the wheel installs them at the
    top of site-packages)."""
    roots: list[Path] = []
    if os.environ.get("GEOGRAM_PREFIX"):
        roots.append(Path(os.environ["GEOGRAM_PREFIX"]))
    spec = importlib.util.find_spec("geogram")  # locate without importing (no initialization)
    if spec is not None and spec.submodule_search_locations:
        roots.extend(Path(p).parent for p in spec.submodule_search_locations)
    for key in ("platlib", "purelib", "data"):
        roots.append(Path(sysconfig.get_paths()[key]))
    roots.append(Path(sys.prefix))
    seen: list[Path] = []
    for root in roots:
        if root not in seen:
            seen.append(root)
    return seen


def find_geogram() -> dict | None:
    """Paths of the geogram headers, static library and bundled shared runtimes, or None."""
    for root in _candidate_roots():
        include = root / "include" / "geogram1"
        if not (include / "geogram" / "points" / "co3ne.h").is_file():
            continue
        static = next(
            (
                root / d / "libgeogram.a"
                for d in ("lib64", "lib")
                if (root / d / "libgeogram.a").is_file()
            ),
            None,
        )
        if static is None:
            continue
        libs_dir = root / "geogram.libs"
        runtimes = sorted(libs_dir.glob("libtbb*.so*")) + sorted(libs_dir.glob("libgomp*.so*"))
        return {"include": include, "static": static, "libs_dir": libs_dir, "runtimes": runtimes}
    return None


class OptionalBuildExt(build_ext):
    """build_ext that turns a failed native build into a warning."""

    failed = False

    def run(self) -> None:
        try:
            super().run()
        except Exception as err:  # noqa: BLE001 - any build failure means "no extension"
            if not self.failed:  # the in-place copy of a failed build fails again: say it once
                _warn(str(err))

    def build_extension(self, ext: Extension) -> None:
        try:
            super().build_extension(ext)
        except Exception as err:  # noqa: BLE001
            self.failed = True
            _warn(str(err), ext.name)


def co3ne_extension() -> list[Extension]:
    if os.environ.get("PCSNET_NO_CO3NE"):
        _warn("PCSNET_NO_CO3NE is set")
        return []
    if not sys.platform.startswith("linux"):
        _warn("only Linux builds are supported")
        return []
    geo = find_geogram()
    if geo is None:
        _warn("geogram headers/libgeogram.a not found (pip install geogram==0.0.7)")
        return []
    try:
        import numpy
    except ImportError:
        _warn("numpy is not importable in the build environment")
        return []
    link_args = [
        str(geo["static"]),
        "-Wl,--exclude-libs,ALL",  # keep geogram's symbols private to this module
        "-Wl,--as-needed",
    ]
    rpaths = ["$ORIGIN/../geogram.libs"]  # installed next to the geogram wheel
    if geo["runtimes"]:
        rpaths.append(str(geo["libs_dir"]))  # editable / in-place builds
        link_args.append(f"-L{geo['libs_dir']}")
        link_args.extend(f"-l:{lib.name}" for lib in geo["runtimes"])
    else:
        link_args.extend(["-ltbb", "-lgomp"])
    link_args.extend(f"-Wl,-rpath,{p}" for p in rpaths)
    link_args.extend(["-lpthread", "-ldl"])
    return [
        Extension(
            EXT_NAME,
            sources=[SOURCE],
            include_dirs=[str(geo["include"]), numpy.get_include()],
            language="c++",
            extra_compile_args=["-std=c++17", "-O2", "-fvisibility=hidden", "-g0"],
            extra_link_args=link_args,
        )
    ]


def fits_extension() -> list[Extension]:
    if os.environ.get("PCSNET_NO_FITS"):
        _warn("PCSNET_NO_FITS is set", FITS_NAME)
        return []
    return [
        Extension(
            FITS_NAME,
            sources=[FITS_SOURCE]
            + [f"pcsnet/_fits/{n}.c" for n in ("grid", "elimination", "relax", "orient")],
            depends=["pcsnet/_fits/grid.h"],
            # no fused multiply-adds: the relaxation's steps match NumPy's arithmetic to the bit
            extra_compile_args=["-O2", "-fvisibility=hidden", "-g0", "-ffp-contract=off"],
        )
    ]


class BuildPyWithModels(build_py):
    """build_py that also copies the shipped models (pcsnet.models.SHIPPED) from models/ into
    the built package as pcsnet/_models, so that a wheel or a non-editable install finds
    them; an editable install reads models/ itself."""

    def run(self) -> None:
        super().run()
        import shutil

        here = Path(__file__).resolve().parent
        names = _shipped_names(here / "pcsnet" / "models.py")
        target = Path(self.build_lib) / "pcsnet" / "_models"
        target.mkdir(parents=True, exist_ok=True)
        for name in names:
            source = here / "models" / name
            if source.is_file():
                shutil.copy2(source, target / name)
            else:
                _warn_models(f"models/{name} is missing; the install will not carry it")


def _shipped_names(models_py: Path) -> list[str]:
    """SHIPPED of pcsnet/models.py, read without importing the package."""
    import ast

    tree = ast.parse(models_py.read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "SHIPPED" for t in node.targets
        ):
            return list(ast.literal_eval(node.value))
    raise RuntimeError("pcsnet/models.py defines no SHIPPED")


def _warn_models(message: str) -> None:
    print(f"WARNING: {message}", file=sys.stderr)


setup(
    ext_modules=co3ne_extension() + fits_extension(),
    cmdclass={"build_ext": OptionalBuildExt, "build_py": BuildPyWithModels},
)
