"""Package layout that pyproject.toml cannot say: the dashboard's ``frontend/`` (templates and static
assets) stays at the top of the repository and ships inside the wheel as ``app/frontend``, where
:func:`app.web.frontend_dir` finds it with importlib.resources. Everything else is in pyproject.toml."""

from setuptools import find_namespace_packages, setup

# namespace packages: the data-only directories (app/migrations, liftcore/study/templates) are packages
# too, as with pyproject's [tool.setuptools.packages.find] that this replaces
packages = find_namespace_packages(include=["liftcore*", "app*"])
packages += ["app.frontend"] + [f"app.frontend.{name}" for name in find_namespace_packages(where="frontend")]

setup(packages=packages, package_dir={"app.frontend": "frontend"})
