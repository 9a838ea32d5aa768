# shimmylab: the REST API and the job worker (one image, two commands; see docker-compose.yml).
#
#   docker build -t shimmylab .
#   docker run --rm -p 8000:8000 shimmylab                 # embedded SQLite, bundled runs calibrated at start
#
# The project is installed as a wheel (not editable): the bundled data (data/gears, data/bench) and the Alembic
# scripts (migrations/) are package data of it (the resource packages shimmylab_data, shimmylab_migrations).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /app
# Dependencies first (a layer that survives code changes), then the code.
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt
COPY calibration/ calibration/
COPY service/ service/
COPY migrations/ migrations/
COPY data/ data/
RUN pip install --no-deps . \
    && rm -rf build *.egg-info \
    && useradd --create-home --uid 10001 shimmylab \
    && mkdir -p /app/var && chown shimmylab /app/var
USER shimmylab

EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health').status != 200)"
CMD ["shimmylab", "serve", "--host", "0.0.0.0", "--port", "8000"]
