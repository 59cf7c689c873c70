# betop-planner with the nuPlan devkit, CPU only.
#
#   docker build -t betop-planner .
#   docker run --rm -v "$PWD/results:/opt/betop-planner/results" betop-planner
#       -> the synthetic closed-loop benchmark of the shipped BeTop checkpoint (results/ on the host)
#   docker run --rm betop-planner betop simulate planner=pdm_closed challenge=cls_r suite=mini
#   docker run --rm -e NUPLAN_DATA_ROOT=/data -e NUPLAN_MAPS_ROOT=/maps -v ...:/data -v ...:/maps betop-planner \
#       python -m betop_planner.nuplan.plugin.cache_source scenario_builder=nuplan_mini scenario_filter=one_of_each_scenario_type cache_dir=/opt/betop-planner/cache/nuplan
#
# The dependency set is requirements/nuplan.txt, the one the devkit is known to run with on
# Python 3.11 (that file says why each pin). The devkit's own run_training.py needs lightning 1.9.5
# and is not supported in this image; train with `betop train`.
FROM python:3.11-slim-bookworm

# the devkit is not on PyPI: installed from its upstream repository at a pinned commit
ARG NUPLAN_DEVKIT_REPO=https://github.com/motional/nuplan-devkit.git
ARG NUPLAN_DEVKIT_COMMIT=e9241677997dd86bfc0bcd44817ab04fe631405b

# NUPLAN_SIMULATION_ALLOW_ANY_BUILDER: the devkit's simulation builder accepts only its own scenario
# builder unless it is set. No PYTHONPATH: the editable install below makes hydra_plugins/ (betop's
# search-path plugin for the devkit's scripts) visible to Hydra (docs/nuplan.md)
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1

# git: the devkit checkout; libgomp1: torch's OpenMP; libglib2.0-0: opencv-python-headless
RUN apt-get update \
    && apt-get install -y --no-install-recommends git libgomp1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

RUN python -m pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu

RUN git clone "${NUPLAN_DEVKIT_REPO}" /opt/nuplan-devkit \
    && git -C /opt/nuplan-devkit checkout --detach "${NUPLAN_DEVKIT_COMMIT}" \
    && rm -rf /opt/nuplan-devkit/.git \
    && python -m pip install --no-deps -e /opt/nuplan-devkit

# the devkit's runtime dependencies: the one pin list docs/nuplan.md also installs (copied alone
# first, so that a source change does not rebuild this layer)
WORKDIR /opt/betop-planner
COPY requirements/nuplan.txt requirements/nuplan.txt
RUN python -m pip install -r requirements/nuplan.txt \
    && python -c "import nuplan.planning.simulation.simulation, nuplan.common.maps.nuplan_map.nuplan_map"

# this package, editable so the shipped checkpoint (betop_planner/checkpoints/) and the
# Hydra search-path plugin (hydra_plugins/) are used from the source tree as they are
COPY . /opt/betop-planner
RUN test -f betop_planner/checkpoints/betop_synthetic_small_0_6.pt \
        || { echo "betop_planner/checkpoints/betop_synthetic_small_0_6.pt is missing from the build context" >&2; exit 1; } \
    && python -m pip install --no-deps -e . \
    && python -c "import betop_planner.nuplan, betop_planner.planners.shipped as s; assert s.SHIPPED_CHECKPOINT.is_file(), s.SHIPPED_CHECKPOINT" \
    && python -c "import hydra_plugins.betop_planner_searchpath.betop_planner_searchpath" \
    && betop scenarios > /dev/null

# the synthetic benchmark: the shipped BeTop planner, non-reactive closed loop, test suite
CMD ["betop", "simulate", "planner=betop", "challenge=closed_loop_nonreactive_agents", "suite=test", "workers=2"]
