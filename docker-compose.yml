# SoA Lab in containers.
#
#   docker compose up                  # the service on SQLite; data in the `soalab-data` volume
#   docker compose --profile postgres --env-file compose.postgres.env up
#                                      # adds PostgreSQL and points the service at it
#
# Panel: http://localhost:8000/ (it embeds the experimenter 3D view); the participant
# display: the link and QR code under the panel's view (/view/display/<token>/).
# The robot models are downloaded on first start into the data volume; on a machine
# without internet, mount a MuJoCo Menagerie checkout and set MENAGERIE_ROOT (see README).

services:
  soalab:
    build: .
    image: soalab:latest
    ports:
      - "8000:8000"
    volumes:
      - soalab-data:/data
      # - /path/to/mujoco_menagerie:/menagerie:ro    # offline models, with MENAGERIE_ROOT below
    environment:
      SOALAB_DATABASE_URL: ${SOALAB_DATABASE_URL:-}
      # Served on the network: the panel asks for this secret (when unset, one is generated
      # and printed in `docker compose logs soalab`).
      SOALAB_EXPERIMENTER_SECRET: ${SOALAB_EXPERIMENTER_SECRET:-}
      SOALAB_PUBLIC_URL: ${SOALAB_PUBLIC_URL:-}
      # MENAGERIE_ROOT: /menagerie
    depends_on:
      postgres:
        condition: service_healthy
        required: false   # only when the postgres profile is active
    restart: unless-stopped
    stop_signal: SIGTERM          # the running trial is closed as interrupted, buffers flushed
    stop_grace_period: 20s

  postgres:
    image: postgres:16
    profiles: ["postgres"]
    environment:
      POSTGRES_USER: soalab
      POSTGRES_PASSWORD: soalab
      POSTGRES_DB: soalab
    volumes:
      - soalab-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U soalab -d soalab"]
      interval: 2s
      retries: 30

volumes:
  soalab-data:
  soalab-pg:
