"""Packaging for betop-planner. The nuPlan devkit is not on PyPI: see README for the ``nuplan`` extra."""

from pathlib import Path

from setuptools import find_namespace_packages, find_packages, setup

ROOT = Path(__file__).parent
version = {}
exec((ROOT / "betop_planner" / "__init__.py").read_text(), version)

setup(
    name="betop-planner",
    version=version["__version__"],
    description="BeTopNet (behavioural topology, NeurIPS 2024) for nuPlan closed-loop planning",
    long_description=(ROOT / "README.md").read_text(encoding="utf-8"),
    long_description_content_type="text/markdown",
    license="Apache-2.0",
    python_requires=">=3.9",
    # hydra_plugins/ is a namespace package (no __init__.py): Hydra discovers our SearchPathPlugin there
    # An explicit root package dir makes setuptools' default editable install a plain .pth entry
    # for the repository root (its "src-layout-ish" case) instead of an import hook: Hydra finds its
    # plugins by listing the hydra_plugins namespace with pkgutil, which cannot see through the hook.
    package_dir={"": "."},
    packages=find_packages(include=["betop_planner", "betop_planner.*"]) + find_namespace_packages(include=["hydra_plugins.*"]),
    include_package_data=True,
    # config/ (Hydra configs) and sim_configs/ (nuPlan simulation presets) live at the top level and
    # reach the package through relative symlinks (betop_planner/config -> config/, and
    # config/nuplan/{betop_benchmark,scenario_filter} -> sim_configs/), so they install as
    # betop_planner/config/... for pkg:// search paths. A package_dir mapping would do the same for
    # wheels but turns the default editable install into an import hook that hides the Hydra plugin.
    package_data={"betop_planner": ["config/*.yaml", "config/**/*.yaml", "scenarios/data/*.yaml", "checkpoints/*"]},
    install_requires=[
        "numpy>=1.23",
        "scipy>=1.9",
        "shapely>=2.0",
        "torch>=2.1",
        "lightning>=2.0,<3",
        "hydra-core>=1.3",
        "matplotlib>=3.6",
        "pillow>=9",
        "tqdm>=4.60",
    ],
    extras_require={
        "test": ["pytest>=7", "ruff>=0.6", "mypy>=2.5"],
        # The devkit itself is installed from its repository (see README); this extra pins the
        # versions it is known to run with on Python 3.11.
        "nuplan": ["SQLAlchemy>=1.4,<2", "protobuf>=3.20,<4", "numpy<2"],
    },
    entry_points={"console_scripts": ["betop=betop_planner.app.cli:main"]},
    classifiers=[
        "Programming Language :: Python :: 3",
        "Topic :: Scientific/Engineering :: Artificial Intelligence",
    ],
)
