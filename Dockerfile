# Keepout HTTP service. The install steps are those of .ci/run (a venv, then pip install -e '.[test]'),
# then the numba kernels are compiled once into the image's on-disk cache (core.warm_up).
FROM python:3.11-slim

RUN useradd --create-home --uid 10001 keepout
WORKDIR /app
COPY . /app
RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/python -m pip install --quiet --upgrade pip \
    && /opt/venv/bin/python -m pip install --quiet -e '.[test]' \
    && /opt/venv/bin/python -c "import core; core.warm_up()" \
    && mkdir -p /data && chown keepout:keepout /data

ENV PATH="/opt/venv/bin:$PATH" \
    KEEPOUT_HOST=0.0.0.0 \
    KEEPOUT_PORT=8000 \
    KEEPOUT_DATA_DIR=/data
VOLUME ["/data"]
EXPOSE 8000
USER keepout

# Shell form, so the port follows KEEPOUT_PORT when a deployment overrides it.
HEALTHCHECK --interval=30s --timeout=3s --start-period=20s \
    CMD python -c "import urllib.request, sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:${KEEPOUT_PORT:-8000}/livez', timeout=2).status != 200)"

CMD ["keepout", "serve"]
