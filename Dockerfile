# One image for the router, the master, the robot and the workpiece (docker-compose.yml;
# docs/deployment.md, "The image"). Build: docker build -t cosim-milling .
# Without a registry or behind a TLS-intercepting proxy: deploy/base-image.sh makes a base image
# locally, then --build-arg PYTHON_IMAGE=<it> --network=host (docs/deployment.md, "Offline").
# No "# syntax=" line: BuildKit would pull its frontend image for it, which fails offline.
ARG PYTHON_IMAGE=python:3.11-slim

# --- builder: a virtual environment with the project and its dependencies ----------------------
# Every dependency ships manylinux wheels for Python 3.11, so no compiler is needed even here; the
# stage exists so that pip, its cache and the sources stay out of the runtime image.
FROM ${PYTHON_IMAGE} AS builder
# extras of pyproject.toml to add, comma-separated (view, report, export): a node needs none
ARG EXTRAS=
# with the view extra: keep the Rerun viewer executable (280 MB, only to open a viewer window
# from inside a container); the SDK (save, serve, connect) is in rerun_bindings either way
ARG WITH_VIEWER=0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# the dependencies in a layer of their own: editing the sources does not download them again
COPY pyproject.toml README.md ./
RUN pip install --only-binary=:all: $(python -c 'import tomllib; print(*tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"])')
COPY cosim cosim
COPY robot_node robot_node
COPY workpiece_node workpiece_node
COPY fixture_node fixture_node
COPY master_node master_node
COPY schemas schemas
# then out of the runtime venv: pip and setuptools (nothing installs at run time; extend the builder
# stage or pass EXTRAS instead), the test suites of the dependencies (numba's, numpy's: 33 MB)
RUN pip install --only-binary=:all: ".${EXTRAS:+[$EXTRAS]}" \
 && if [ "$WITH_VIEWER" != "1" ]; then rm -f /opt/venv/lib/python3.11/site-packages/rerun_cli/rerun; fi \
 && python -m pip uninstall --yes --quiet pip setuptools \
 && find /opt/venv/lib/python3.11/site-packages -mindepth 2 -type d -name tests -prune -exec rm -rf {} +

# --- runtime --------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    XDG_CACHE_HOME=/opt/cosim-cache \
    MPLCONFIGDIR=/tmp/matplotlib
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin cosim \
 && mkdir -p /opt/cosim-cache /runs \
 && chown cosim:cosim /runs
COPY --from=builder /opt/venv /opt/venv
WORKDIR /app
COPY scenarios scenarios
# compile the numba kernels once, into the image (the cache is keyed on the sources; a different
# CPU at run time only costs a recompilation); any uid may add to it (compose's COSIM_UID)
RUN cosim run scenarios/short.toml --out /tmp/warm/run --quiet --set scenario.duration_s=0.02 \
 && cosim mono scenarios/short.toml --out /tmp/warm/mono --quiet --set scenario.duration_s=0.02 \
 && rm -rf /tmp/warm && chmod -R a+rwX /opt/cosim-cache
USER cosim
EXPOSE 7447
# docker-compose.yml gives each service its command; alone, the image is a router
CMD ["cosim", "router", "--listen", "tcp/0.0.0.0:7447"]
