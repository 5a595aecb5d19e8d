# syntax=docker/dockerfile:1
# One image per imubus service, built from one file:
#   docker build --target acquire -t imubus-acquire .    (likewise calibrate, fuse, viz, record)
# or all at once with `docker compose build`. Every target holds the contract library and its own
# service package only (acquire, calibrate and fuse carry no rerun), runs as a non-root user and
# needs no network at run time.

ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /nonexistent imubus
WORKDIR /src
COPY constraints.txt ./
COPY libs/contract libs/contract
RUN pip install -c constraints.txt ./libs/contract

FROM base AS secure
# The one-shot deployment writer of docker-compose.yml (runs as root to hand the files to the services' user).
RUN pip install -c constraints.txt "./libs/contract[secure]"
ENTRYPOINT ["python", "-m", "imubus_contract.secure"]

FROM base AS acquire
COPY services/acquire services/acquire
RUN pip install -c constraints.txt ./services/acquire
USER imubus
ENTRYPOINT ["imubus-acquire"]

FROM base AS calibrate
COPY services/calibrate services/calibrate
RUN pip install -c constraints.txt ./services/calibrate
USER imubus
ENTRYPOINT ["imubus-calibrate"]

FROM base AS fuse
COPY services/fuse services/fuse
RUN pip install -c constraints.txt ./services/fuse
USER imubus
ENTRYPOINT ["imubus-fuse"]

FROM base AS viz
COPY services/viz services/viz
RUN pip install -c constraints.txt ./services/viz \
 && mkdir -p /data && chown imubus:imubus /data
# Recordings land here; docker-compose.yml mounts a named volume on it.
VOLUME ["/data"]
USER imubus
EXPOSE 9090 9876
ENTRYPOINT ["imubus-viz"]

FROM base AS record
COPY services/record services/record
RUN pip install -c constraints.txt ./services/record \
 && mkdir -p /data && chown imubus:imubus /data
# Recordings land here: mount a volume on it (docker run -v recordings:/data ... /data/run1.mcap).
VOLUME ["/data"]
USER imubus
ENTRYPOINT ["imubus-record"]
