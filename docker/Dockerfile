# stalkbot's operator console and API in a container (docker/compose.yaml adds PostgreSQL).
# Build from the repository root:  docker build -f docker/Dockerfile -t stalkbot .
# Run alone (SQLite in the /data volume):  docker run -p 8000:8000 -p 8001:8001 -p 8080:8080 -v stalkbot:/data stalkbot
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The libraries Open3D's wheel links against (scripts/setup.sh installs the same ones).
# Unpinned on purpose: the base image's Debian release fixes the versions, and pinning
# them would refuse its security updates.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/stalkbot
COPY pyproject.toml README.md ./
COPY pipeline pipeline
COPY hardware hardware
COPY server server
COPY web web
RUN pip install . && python -c "import open3d, cv2, pipeline, server.app"

# A non-root user owns only the data volume.
RUN groupadd --gid 10001 stalkbot \
    && useradd --create-home --uid 10001 --gid 10001 stalkbot \
    && mkdir /data && chown 10001:10001 /data
USER 10001:10001
VOLUME ["/data"]

# Listen on every address inside the container; the 3-D view (viser) and the safety path (the
# e-stop's own process) have ports of their own.
ENV STALKBOT_DATA=/data \
    STALKBOT_HOST=0.0.0.0 \
    STALKBOT_PORT=8000 \
    STALKBOT_SAFETY_PORT=8001 \
    STALKBOT_VIEWER_PORT=8080
EXPOSE 8000 8001 8080

# The first start makes a small twin field (about a minute) before /api/health answers.
HEALTHCHECK --interval=30s --timeout=5s --start-period=180s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"]

CMD ["stalkbot", "serve"]
