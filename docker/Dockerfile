# anatomap REST service. Build from the repository root:
#   docker build -f docker/Dockerfile -t anatomap .
# The install is the README's (`pip install .`); nothing else is added.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    ANATOMAP_DATA_DIR=/data

RUN useradd --create-home --uid 10001 --user-group anatomap \
    && mkdir -p /data && chown anatomap:anatomap /data

WORKDIR /opt/anatomap
COPY pyproject.toml README.md* ./
COPY planner ./planner
COPY pipeline ./pipeline
COPY service ./service
RUN pip install .

USER anatomap
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)"]

CMD ["anatomap", "serve", "--host", "0.0.0.0", "--port", "8000"]
