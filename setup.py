"""Maps the repository's top-level source folders into the single ``langocc`` namespace.

pipeline/ -> langocc.pipeline, cli/ -> langocc.cli, schemas/ -> langocc.schemas, langocc/ -> langocc.
Nothing named ``pipeline``, ``cli`` or ``schemas`` lands at the top of site-packages.
"""
import os

from setuptools import setup

ROOTS = {"langocc": "langocc", "pipeline": "langocc.pipeline", "cli": "langocc.cli", "schemas": "langocc.schemas"}


def _packages():
    packages, package_dir = [], {}
    for folder, name in ROOTS.items():
        for dirpath, dirnames, filenames in os.walk(folder):
            dirnames[:] = [d for d in dirnames if not d.startswith((".", "__"))]
            if "__init__.py" not in filenames:
                continue
            rel = os.path.relpath(dirpath, folder)
            pkg = name if rel == "." else name + "." + rel.replace(os.sep, ".")
            packages.append(pkg)
            package_dir[pkg] = dirpath
    return packages, package_dir


packages, package_dir = _packages()
setup(packages=packages, package_dir=package_dir)
