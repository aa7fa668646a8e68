# Override: Postgres instead of SQLite (needs a registry for the postgres image).
#   DEXOPT_PG_PASSWORD=... docker-compose -f deploy/compose.yaml -f deploy/compose.postgres.yaml up -d
services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_DB: dexopt
      POSTGRES_PASSWORD: ${DEXOPT_PG_PASSWORD:?set DEXOPT_PG_PASSWORD}
    volumes:
      - dexopt-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "postgres", "-d", "dexopt"]
      interval: 3s
      retries: 20
    restart: unless-stopped

  coordinator:
    environment:
      DEXOPT_DB: postgres://postgres:${DEXOPT_PG_PASSWORD}@postgres:5432/dexopt
    depends_on:
      postgres:
        condition: service_healthy

volumes:
  dexopt-pg:
