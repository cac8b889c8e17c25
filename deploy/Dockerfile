# quaketag service image: `quaketag api`, `quaketag worker`, `quaketag serve`.
#
#   docker build -f deploy/Dockerfile -t quaketag .              (from the repository root)
#   docker build -f deploy/Dockerfile --target sim -t quaketag-sim .   (+ the simulator, for replay)
#
# torch comes from the PyTorch CPU index: the default index would pull a multi-GB CUDA build.

FROM python:3.11-slim AS service

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY service ./service
COPY clients ./clients
COPY bench ./bench
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" . \
    && useradd --create-home --uid 10001 quaketag \
    && mkdir -p /data && chown quaketag /data

USER quaketag
WORKDIR /home/quaketag
ENV QUAKETAG_DATA_DIR=/data
EXPOSE 8000

HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"]

CMD ["quaketag", "api", "--host", "0.0.0.0", "--port", "8000"]


# The phone-fleet replay of the demo profile: the simulator needs OpenSees (BLAS, LAPACK).
FROM service AS sim
USER root
RUN apt-get update \
    && apt-get install -y --no-install-recommends libblas3 liblapack3 \
    && rm -rf /var/lib/apt/lists/* \
    && pip install --extra-index-url https://download.pytorch.org/whl/cpu "/src[sim]"
USER quaketag
HEALTHCHECK NONE
CMD ["quaketag", "--help"]
