# SoA Lab service image: the twin, the web panel and both 3D views.
FROM python:3.11-slim

ENV UV_LINK_MODE=copy \
    UV_COMPILE_BYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    SOALAB_HOST=0.0.0.0 \
    SOALAB_DATA_DIR=/data \
    MENAGERIE_CACHE_DIR=/data/menagerie-cache

RUN pip install --no-cache-dir uv
WORKDIR /app
COPY pyproject.toml uv.lock README.md ./
RUN uv sync --locked --no-dev --no-install-project
COPY backend ./backend
COPY sim ./sim
COPY frontend ./frontend
COPY migrations ./migrations
COPY alembic.ini ./
RUN uv sync --locked --no-dev
# The IK step's compiled kernels (numba), cached in the image: no compile at the first start.
RUN uv run --no-dev python -c "from sim.cartesian import load_kernels; load_kernels()"

VOLUME ["/data"]
# The 3D views listen on the container's loopback; the service relays them on 8000.
EXPOSE 8000
CMD ["uv", "run", "--no-dev", "soalab", "serve"]
