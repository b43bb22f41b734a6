# syntax=docker/dockerfile:1
#
# charsim image: the Typer CLI `charsim` with headless SUMO 1.28 (PyPI wheels) and CPU torch.
#
#   docker build -f docker/Dockerfile -t charsim .          # from the repository root
#   docker run --rm -p 8000:8000 -e CHARSIM_TOKEN=s3cret -v "$PWD/runs:/app/runs" charsim
#                                                           # the service on :8000
#   docker run --rm -v "$PWD/runs:/app/runs" charsim run --out /app/runs/demo
#
# Two stages: `builder` fills a virtual environment in /opt/venv, `runtime` copies it onto a
# clean slim image with the few system libraries SUMO's wheels do not bundle.

# `python:3.11-slim` alone now follows Debian's current release; pin bookworm so the apt
# package names below stay valid. Every stage uses the same image, so the venv built in
# `builder` (whose interpreter symlinks point at /usr/local/bin/python3.11) runs in `runtime`.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------------------------------------
# builder: every Python dependency, then the package itself, into /opt/venv.
FROM ${PYTHON_IMAGE} AS builder

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

RUN python -m venv /opt/venv

# torch first, from the CPU index: from PyPI an unpinned (or any) torch is the multi-GB CUDA
# build. Keep the version in step with pyproject.toml and the Makefile. Its own layer, so
# editing pyproject.toml does not download torch again.
ARG TORCH_VERSION=2.13.0
RUN pip install "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu

# The remaining dependencies, read from pyproject.toml alone, so this layer survives source
# edits. torch==X in that list is already met by X+cpu; the check catches a pin that drifted
# from TORCH_VERSION (pip would then have pulled the CUDA build from PyPI).
# CHARSIM_EXTRAS: optional-dependency groups of pyproject.toml to add, comma-separated
# (`ray` for `charsim serve --backend ray` and the compose file's Ray head).
ARG CHARSIM_EXTRAS=""
WORKDIR /src
COPY pyproject.toml ./
RUN set -eux; \
    CHARSIM_EXTRAS="${CHARSIM_EXTRAS}" python -c "import os, tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; extras = [e for e in os.environ['CHARSIM_EXTRAS'].split(',') if e]; print('\n'.join(p['dependencies'] + [r for e in extras for r in p['optional-dependencies'][e]]))" \
        > /tmp/requirements.txt; \
    pip install -r /tmp/requirements.txt; \
    python -c "import torch; assert torch.version.cuda is None, 'CUDA torch installed: ' + torch.__version__"; \
    rm /tmp/requirements.txt

# The package itself (a regular, non-editable install). pyproject names README.md as the long
# description; the `README.md*` glob (next to a file that always exists, which both the classic
# builder and BuildKit need) keeps COPY from failing while it does not exist: setuptools only
# warns then.
COPY pyproject.toml README.md* ./
COPY charsim/ charsim/
COPY cli/ cli/
COPY sumo_nets/ sumo_nets/
RUN pip install --no-deps .

# ---------------------------------------------------------------------------------------------
# runtime
FROM ${PYTHON_IMAGE} AS runtime

# SUMO_HOME is not required (charsim derives it from the eclipse-sumo wheel); it is set for
# SUMO's own tools and for anyone using traci/sumolib directly in the container.
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    SUMO_HOME=/opt/venv/lib/python3.11/site-packages/sumo

# System libraries the SUMO wheels do not bundle (readelf -d / ldd of sumo/bin/sumo,
# libsumo/_libsumo.so and the bundled *.libs/*.so): libX11.so.6, libXext.so.6, libXrender.so.1
# (FOX), libGL.so.1 (FOX/GLU are linked even into the headless sumo and _libsumo.so),
# libatomic.so.1 (bundled Arrow/Parquet), libexpat.so.1 (bundled fontconfig, GDAL).
# libstdc++6, libgcc-s1, zlib1g and libc6 are already in the slim image; libexpat1 normally is
# too and is listed so that does not have to be relied on. libgl1 pulls in Mesa (~200 MB); a
# headless run only needs libGL to load, but the safe, tested-by-everyone path is the package.
RUN set -eux; \
    apt-get update; \
    apt-get install -y --no-install-recommends \
        libatomic1 \
        libexpat1 \
        libgl1 \
        libx11-6 \
        libxext6 \
        libxrender1; \
    rm -rf /var/lib/apt/lists/*; \
    ldconfig

# Non-root user; the ids are build args so a bind-mounted ./runs can belong to the host user
# (`--build-arg CHARSIM_UID=$(id -u) --build-arg CHARSIM_GID=$(id -g)`). A GID the image
# already has (e.g. 20 from macOS) is reused rather than created.
ARG CHARSIM_UID=1000
ARG CHARSIM_GID=1000
RUN set -eux; \
    getent group "${CHARSIM_GID}" > /dev/null || groupadd --gid "${CHARSIM_GID}" charsim; \
    useradd --uid "${CHARSIM_UID}" --gid "${CHARSIM_GID}" --create-home \
        --shell /usr/sbin/nologin charsim

COPY --from=builder /opt/venv /opt/venv

# Fail the build, not the first run, when a shared library or package data is missing:
# load libsumo and the sumo binary, then simulate a few steps through the installed CLI with
# each backend (libsumo in-process, traci over a local socket to the sumo binary).
RUN set -eux; \
    charsim --version; \
    python -c "import libsumo, sumolib, traci, torch; print('torch', torch.__version__)"; \
    "${SUMO_HOME}/bin/sumo" --version > /dev/null; \
    charsim run --steps 5 --quiet --out /tmp/smoke; \
    charsim run --steps 5 --quiet --backend traci --out /tmp/smoke-traci; \
    rm -rf /tmp/smoke /tmp/smoke-traci

WORKDIR /app
RUN mkdir -p /app/runs && chown -R "${CHARSIM_UID}:${CHARSIM_GID}" /app
USER charsim
# Declared after the chown, so a fresh anonymous/named volume starts out owned by charsim.
VOLUME ["/app/runs"]

# 8000: the HTTP service (`charsim serve`).
EXPOSE 8000
# 8813: TraCI, for co-simulation clients outside the container connecting to SUMO inside it.
# Only used with `sim.backend: traci` and `sim.traci_port: 8813` (otherwise a free port is
# picked and nothing can reach it from outside); needs `docker run -p 8813:8813`.
EXPOSE 8813

# The service's health, with the token from the environment when one is set (the slim image
# has no curl; Python's urllib does the request).
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as u; t = os.environ.get('CHARSIM_TOKEN'); r = u.Request('http://127.0.0.1:8000/v1/health', headers={'Authorization': 'Bearer ' + t} if t else {}); u.urlopen(r, timeout=4)"]

ENTRYPOINT ["charsim"]
# Default: the co-simulation service on every interface of the container. It refuses to
# start without a token: pass one with `-e CHARSIM_TOKEN=...`. Sessions' run directories
# go to the /app/runs volume. `docker run ... charsim run --out /app/runs/demo` still runs
# one scenario as before.
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--runs-dir", "/app/runs/service"]
