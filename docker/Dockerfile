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

# The four folders become one package, anatomap.{planner,pipeline,service,cli}. The sources
# are removed after the install, so that nothing but the installed package can be imported
# (a bare `planner/` in the working directory would otherwise be importable as `planner`).
WORKDIR /tmp/anatomap-src
COPY pyproject.toml README.md* ./
COPY planner ./planner
COPY pipeline ./pipeline
COPY service ./service
COPY cli ./cli
RUN pip install . \
    && cd / && rm -rf /tmp/anatomap-src \
    && python -c "import anatomap.planner, anatomap.pipeline, anatomap.service, anatomap.cli" \
    && ! python -c "import planner" 2>/dev/null

WORKDIR /home/anatomap

USER anatomap
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)"]

CMD ["anatomap", "serve", "--host", "0.0.0.0", "--port", "8000"]
