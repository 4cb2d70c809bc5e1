# The operator console with PostgreSQL:  docker compose -f docker/compose.yaml up --build
# The first start prints a one-time login URL:  docker compose -f docker/compose.yaml logs stalkbot
# The database is not published outside the compose network; set STALKBOT_DB_PASSWORD to
# choose its password.
name: stalkbot

services:
  db:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: stalkbot
      POSTGRES_PASSWORD: ${STALKBOT_DB_PASSWORD:-stalkbot}
      POSTGRES_DB: stalkbot
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U stalkbot -d stalkbot"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  stalkbot:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: stalkbot:latest
    environment:
      DATABASE_URL: postgresql+psycopg://stalkbot:${STALKBOT_DB_PASSWORD:-stalkbot}@db:5432/stalkbot
    depends_on:
      db:
        condition: service_healthy
    ports:
      - "8000:8000"
      - "8001:8001"
      - "8080:8080"
    volumes:
      - data:/data
    restart: unless-stopped

volumes:
  pgdata:
  data:
