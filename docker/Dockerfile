# stalkbot on Debian with Python 3.11: the same two commands as the README, in a container.
# Build from the repository root:  docker build -f docker/Dockerfile -t stalkbot .
FROM python:3.11-slim-bookworm
WORKDIR /opt/stalkbot
COPY . .
RUN ./scripts/setup.sh
ENV PATH="/opt/stalkbot/.venv/bin:${PATH}"
CMD ["stalkbot", "demo"]
