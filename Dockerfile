# One image for every concord service; docker-compose.yml picks the process:
#   python -m plant | segment_agent | tip_leader | recorder | bus_config.transport.router
#
# With Docker Hub:
#   docker build -t concord .
# Offline, from a local base image and a wheelhouse built on the host
# (see docs/compose.md and tests/docker/run_compose_test.py):
#   pip wheel -w wheels "setuptools>=68" <the core dependencies of pyproject.toml>
#   docker build -t concord --build-arg BASE_IMAGE=concord-base:bookworm --build-arg WHEELHOUSE=wheels .
# The image holds the core dependencies, the Rerun SDK and viewer among them (the recorder's
# --rerun streaming, the viewer service); --build-arg EXTRAS=dev adds the test tools.
#
# Plain Dockerfile syntax (no BuildKit features), so the classic builder of an
# older engine builds it too.  The base needs python3 >= 3.11 with venv.

ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG WHEELHOUSE=
ARG EXTRAS=
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
# Dependencies first, in their own layer: it is rebuilt only when pyproject.toml
# or the wheelhouse changes, not on every source edit.  With WHEELHOUSE unset the
# second source is pyproject.toml again (a harmless duplicate).
COPY pyproject.toml ${WHEELHOUSE:-pyproject.toml} /tmp/wheelhouse/
RUN set -eu; \
    python3 -m venv /opt/concord; \
    /opt/concord/bin/python -c 'import sys, tomllib; \
p = tomllib.load(open("/tmp/wheelhouse/pyproject.toml", "rb"))["project"]; \
extras = sys.argv[1].replace(",", " ").split(); \
reqs = ["setuptools>=68", *p["dependencies"], *(r for e in extras for r in p["optional-dependencies"][e])]; \
print("\n".join(reqs))' "$EXTRAS" > /tmp/requirements.txt; \
    cat /tmp/requirements.txt
RUN set -eu; \
    if [ -n "$WHEELHOUSE" ]; then src="--no-index --find-links /tmp/wheelhouse"; else src=""; fi; \
    /opt/concord/bin/pip install $src -r /tmp/requirements.txt
# Then the project itself: no dependencies to fetch, no build isolation (setuptools is in the venv).
COPY . /src
RUN /opt/concord/bin/pip install --no-index --no-deps --no-build-isolation /src \
    && /opt/concord/bin/python -c "import plant.process, segment_agent.process, tip_leader.process, \
recorder.process, bus_config.transport.router, concord.cli.main"

FROM ${BASE_IMAGE}
COPY --from=build /opt/concord /opt/concord
ENV PATH=/opt/concord/bin:$PATH PYTHONUNBUFFERED=1 HOME=/tmp/concord-home MPLCONFIGDIR=/tmp/concord-home/mpl
RUN mkdir -p /tmp/concord-home /runs \
    && if command -v rerun >/dev/null; then rerun analytics disable >/dev/null 2>&1 || true; fi
WORKDIR /runs
LABEL org.opencontainers.image.title="concord" \
      org.opencontainers.image.description="Decentralized consensus kinematic control of soft continuum robots over Zenoh"
CMD ["python", "-m", "concord", "--help"]
