ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
# Keepout HTTP service. Layers, slowest-changing first:
#   1. a venv with the pinned runtime dependencies (requirements.lock), built from pyproject.toml's
#      dependency list only, so editing the source does not reinstall them;
#   2. keepout itself, a non-editable install without the test extra (the source is not kept);
#   3. the numba kernels compiled, as the runtime user, into a cache that user owns, so a fresh
#      container loads them instead of compiling (numba ignores a cache it cannot write), and is
#      ready in seconds.
# Any Debian-like base with python3 and python3-venv works (python:3.11-slim, or the local
# local/python:3.11-bookworm where no image registry is reachable); it needs no `python` command.

RUN useradd --create-home --uid 10001 keepout \
    && python3 -m venv /opt/venv \
    && mkdir -p /data /var/cache/keepout/numba \
    && chown keepout:keepout /data /var/cache/keepout/numba
ENV PATH="/opt/venv/bin:$PATH" \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /build
COPY pyproject.toml requirements.lock ./
RUN python -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep='\n')" > runtime.txt \
    && python -m pip install --quiet --no-cache-dir -c requirements.lock pip \
    && python -m pip install --quiet --no-cache-dir -c requirements.lock -r runtime.txt setuptools

COPY README.md ./
COPY core ./core
COPY schemas ./schemas
COPY service ./service
RUN python -m pip install --quiet --no-cache-dir --no-deps --no-build-isolation . \
    && python -m pip check \
    && cd / && rm -rf /build

ENV NUMBA_CACHE_DIR=/var/cache/keepout/numba \
    KEEPOUT_HOST=0.0.0.0 \
    KEEPOUT_PORT=8000 \
    KEEPOUT_DATA_DIR=/data
USER keepout
WORKDIR /home/keepout
# Run from here, with no source tree in sight, the build imports the installed files, the ones
# `keepout serve` loads, so the cache entries match. core.warm_up() compiles everything a solve runs
# compiled: the KKT acceptance check and the Riccati kernels.
# numba keys the entries to this CPU: on another CPU model each fresh container compiles once.
RUN python -c "import core; core.warm_up()"

VOLUME ["/data"]
EXPOSE 8000

# Shell form, so the port follows KEEPOUT_PORT when a deployment overrides it.
HEALTHCHECK --interval=30s --timeout=3s --start-period=20s \
    CMD python -c "import urllib.request, sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:${KEEPOUT_PORT:-8000}/livez', timeout=2).status != 200)"

CMD ["keepout", "serve"]
