# betop-planner with the nuPlan devkit, CPU only.
#
#   docker build -t betop-planner .
#   docker run --rm -v "$PWD/results:/opt/betop-planner/results" betop-planner
#       -> the synthetic closed-loop benchmark of the shipped BeTop checkpoint (results/ on the host)
#   docker run --rm betop-planner betop simulate planner=pdm_closed challenge=cls_r suite=mini
#   docker run --rm -e NUPLAN_DATA_ROOT=/data -e NUPLAN_MAPS_ROOT=/maps -v ...:/data -v ...:/maps betop-planner \
#       python -m betop_planner.nuplan.cache_source scenario_builder=nuplan_mini scenario_filter=one_of_each_scenario_type cache_dir=/opt/betop-planner/cache/nuplan
#
# The dependency set is the one the devkit is known to run with on Python 3.11 (numpy 1.26,
# SQLAlchemy 1.4, shapely 2.0, protobuf 3.20, hydra-core 1.3). run_simulation.py only needs
# pytorch_lightning's seed_everything, which 2.x keeps, so the image carries lightning /
# pytorch-lightning 2.6.6 (betop's trainer) instead of the devkit's 1.9.5 pin (checked: the devkit's
# run_simulation.py runs our planner on a synthetic scenario with 2.6.6). The devkit's own
# run_training.py needs 1.9.5 and is not supported in this image; train with `betop train`.
FROM python:3.11-slim-bookworm

# the devkit is not on PyPI: installed from its upstream repository at a pinned commit
ARG NUPLAN_DEVKIT_REPO=https://github.com/motional/nuplan-devkit.git
ARG NUPLAN_DEVKIT_COMMIT=e9241677997dd86bfc0bcd44817ab04fe631405b

# NUPLAN_SIMULATION_ALLOW_ANY_BUILDER: the devkit's simulation builder accepts only its own scenario
# builder unless it is set; PYTHONPATH: hydra_plugins/ (betop's search-path plugin for the devkit's
# scripts) is found from the source tree
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1 \
    PYTHONPATH=/opt/betop-planner

# git: the devkit checkout; libgomp1: torch's OpenMP; libglib2.0-0: opencv-python-headless
RUN apt-get update \
    && apt-get install -y --no-install-recommends git libgomp1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

RUN python -m pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu

RUN git clone "${NUPLAN_DEVKIT_REPO}" /opt/nuplan-devkit \
    && git -C /opt/nuplan-devkit checkout --detach "${NUPLAN_DEVKIT_COMMIT}" \
    && rm -rf /opt/nuplan-devkit/.git \
    && python -m pip install --no-deps -e /opt/nuplan-devkit

# the devkit's runtime dependencies, pinned to the working set (the devkit's own requirements
# files pin versions that do not build on Python 3.11); joblib is beyond that set: the devkit's
# training feature cache imports it
RUN python -m pip install \
        "numpy==1.26.4" "hydra-core==1.3.2" "omegaconf==2.3.1" "SQLAlchemy==1.4.54" "shapely==2.0.7" \
        "protobuf==3.20.3" "pandas==2.2.3" "scipy==1.13.1" "geopandas==0.14.4" "pyogrio==0.10.0" \
        "rtree==1.4.1" "pyquaternion==0.9.9" "casadi==3.8.2" "opencv-python-headless==4.10.0.84" \
        "tqdm==4.70.1" "psutil==7.2.2" "retry==0.9.2" "boto3==1.40.61" "aioboto3==15.5.0" \
        "aiofiles==25.1.0" "cachetools==8.0.5" "urllib3==1.26.20" "pillow==13.0.0" "matplotlib==3.9.4" \
        "rasterio==1.4.4" "lightning==2.6.6" "pytorch-lightning==2.6.6" "requests==2.34.2" "msgpack==1.2.4" "ujson==6.1.0" \
        "tensorboard==2.14.1" "pyarrow==17.0.0" "ray==2.61.0" "pyinstrument==5.1.4" "bokeh==2.4.3" \
        "setuptools==80.9.0" "pytest==9.2.0" "joblib==1.4.2" \
    && python -c "import nuplan.planning.simulation.simulation, nuplan.common.maps.nuplan_map.nuplan_map"

# this package, editable so the shipped checkpoint (betop_planner/checkpoints/) and the
# Hydra search-path plugin (hydra_plugins/) are used from the source tree as they are
WORKDIR /opt/betop-planner
COPY . /opt/betop-planner
RUN test -f betop_planner/checkpoints/betop_synthetic_small_0_6.pt \
        || { echo "betop_planner/checkpoints/betop_synthetic_small_0_6.pt is missing from the build context" >&2; exit 1; } \
    && python -m pip install --no-deps -e . \
    && python -c "import betop_planner.nuplan, betop_planner.planners.shipped as s; assert s.SHIPPED_CHECKPOINT.is_file(), s.SHIPPED_CHECKPOINT" \
    && python -c "import hydra_plugins.betop_planner_searchpath.betop_planner_searchpath" \
    && betop scenarios > /dev/null

# the synthetic benchmark: the shipped BeTop planner, non-reactive closed loop, test suite
CMD ["betop", "simulate", "planner=betop", "challenge=closed_loop_nonreactive_agents", "suite=test", "workers=2"]
