# One image for every navtest service (base, rover, evaluator, recorder, viewer, router).
#   docker build -t navtest:0.1.0 .
# Stage 1 builds a virtual environment (with a compiler in case a dependency has no wheel for
# the platform, e.g. arm64 robots); stage 2 copies only that venv onto a clean slim base, so
# no compiler, headers or pip cache are left in the image that runs in the field.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/navtest
WORKDIR /src
# dependencies first (cached across source edits): pyproject.toml pins eclipse-zenoh exactly,
# the same version as the compose router image
COPY pyproject.toml README.md ./
COPY navtest ./navtest
COPY navtest_cli ./navtest_cli
COPY base_station ./base_station
COPY rover_agent ./rover_agent
COPY evaluator ./evaluator
COPY viewer ./viewer
RUN /opt/navtest/bin/pip install --no-compile . \
    && /opt/navtest/bin/python -m compileall -q /opt/navtest/lib \
    && /opt/navtest/bin/navtest --version

FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="navtest" \
      org.opencontainers.image.description="navigation-accuracy test rig: RTK GNSS over Zenoh"
# a fixed, unprivileged uid/gid: the deploy/certs keys are chowned to it (docs/deploy.md);
# dialout so a serial receiver passed through with compose.devices.yaml can be opened
RUN groupadd --system --gid 10001 navtest \
    && useradd --system --uid 10001 --gid navtest --groups dialout \
       --home-dir /nonexistent --no-create-home --shell /usr/sbin/nologin navtest \
    && mkdir -p /data/recordings /data/reports /data/journals \
    && chown -R navtest:navtest /data
COPY --from=build /opt/navtest /opt/navtest
ENV PATH=/opt/navtest/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib
USER navtest:navtest
WORKDIR /data
VOLUME ["/data/recordings", "/data/reports", "/data/journals"]
ENTRYPOINT ["navtest"]
CMD ["--help"]
