# syntax=docker/dockerfile:1
# The fdir image: every `fdir` command, run as an unprivileged user, with the simulator's
# numba kernels compiled while the image is built (a container starts flying at once instead
# of compiling for a minute). Build from the repository root:
#   docker build -f docker/Dockerfile -t fdir .
ARG PYTHON_VERSION=3.11

FROM python:${PYTHON_VERSION}-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# a compiler for any dependency without a wheel for this platform; it stays in this stage
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/fdir
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY fdir fdir
COPY simulator simulator
COPY models models
COPY service service
COPY api api
COPY examples/scenarios examples/scenarios
RUN /opt/fdir/bin/pip install . && /opt/fdir/bin/fdir --version

FROM python:${PYTHON_VERSION}-slim AS runtime
# the OpenMP runtime, for a dependency the build stage compiled from source with it
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/fdir --create-home fdir
COPY --from=build /opt/fdir /opt/fdir
COPY examples/scenarios /opt/fdir/scenarios
# numba keys its cache on the CPU: "generic" makes the kernels compiled here valid on any
# x86-64 host rather than on this build machine's CPU model only
ENV PATH=/opt/fdir/bin:$PATH \
    NUMBA_CACHE_DIR=/opt/fdir/numba-cache \
    NUMBA_CPU_NAME=generic \
    PYTHONUNBUFFERED=1
RUN mkdir "$NUMBA_CACHE_DIR" && chown fdir:fdir "$NUMBA_CACHE_DIR"
USER fdir
WORKDIR /var/lib/fdir
# one short closed-loop pass with the diagnosis and the estimator's reset recovery in process
# compiles every kernel the satellite and estimator processes use, one without the loop the
# batch kernel of `fdir simulate`
RUN fdir simulate --duration-s 20 --fdir innovation-chi2 --recovery reset --quiet >/dev/null \
    && fdir simulate --duration-s 20 --quiet >/dev/null
EXPOSE 7447 8000
CMD ["fdir", "--help"]
